"""Formal verification of single-network controllers, natively in torch.

* :mod:`~cocktail.verify.bounds`: interval bound propagation and CROWN linear bounds over layer lists;
* :mod:`~cocktail.verify.lipschitz`: Lipschitz bounds (also reported by the evaluation);
* :mod:`~cocktail.verify.bernstein`: ReachNN's Bernstein approximation with a sound error bound;
* :mod:`~cocktail.verify.reach`: the closed-loop step on zonotopes (clean or under observation attack) and reach;
* :mod:`~cocktail.verify.certify`: the certified safe rate over X0, grid invariant sets, return boxes;
* :mod:`~cocktail.verify.readers`: controller files (ONNX, checkpoints, exports, POLAR) as layer lists;
* :mod:`~cocktail.verify.reachnn`: the ReachNN benchmark plants; :mod:`~cocktail.verify.polar`: their file format;
* :mod:`~cocktail.verify.run`: the ``verify`` stage and its registry of verifiers; ``python -m cocktail.verify``
  runs it on any controller file.
"""
