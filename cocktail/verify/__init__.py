"""Formal verification of single-network controllers, natively in torch.

* :mod:`~cocktail.verify.bounds`: interval bound propagation and CROWN linear bounds;
* :mod:`~cocktail.verify.lipschitz` (outside this package, shared with evaluation): Lipschitz bounds;
* :mod:`~cocktail.verify.bernstein`: ReachNN's Bernstein approximation with a sound error bound;
* :mod:`~cocktail.verify.reach`: zonotope reachability and grid-based invariant sets of the closed loop;
* :mod:`~cocktail.verify.run`: the ``verify`` stage and its registry of verifiers; ``python -m cocktail.verify``
  runs it on any controller file.
"""
