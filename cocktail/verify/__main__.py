"""``python -m cocktail.verify system=S verifier=all verifier.path=controller.onnx``: verify any controller file.

The same Hydra config as ``cocktail.main`` (so a user plant and its YAML work here too), running the verify stage
alone; results go to ``verification.json`` and ``figures/`` in the Hydra run dir.
"""

import sys
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from cocktail.cli import check_group_options, plain_errors
from cocktail.config import register
from cocktail.io import exclusive
from cocktail.verify.run import validate_for_verification, verify_controllers

register()


@hydra.main(version_base="1.3", config_path="../../conf", config_name="config")
def main(cfg: DictConfig) -> None:
    with plain_errors("cocktail.verify"):
        validate_for_verification(cfg)
        torch.set_num_threads(cfg.num_threads)  # as the pipeline: small batched ops gain nothing from more threads
        run_dir = Path(HydraConfig.get().runtime.output_dir)
        with exclusive(run_dir):
            out = verify_controllers(cfg, run_dir)
    for name, result in out["controllers"].items():
        print(f"{name}:")
        for verifier, figures in result.items():
            print(f"  {verifier}: {summary(figures)}")
    print(f"written: {run_dir / 'verification.json'} (every figure; the sets and counterexamples beside it)")


def summary(figures: dict) -> str:
    """The scalar figures of one verifier's result, on one line."""
    def fmt(v):
        return f"{v:.4g}" if isinstance(v, float) else str(v)
    return ", ".join(f"{k} {fmt(v)}" for k, v in figures.items() if isinstance(v, (str, int, float, bool)))


if __name__ == "__main__":
    with plain_errors("cocktail.verify"):
        check_group_options(sys.argv[1:])
    if not any(a.startswith("hydra.job.name=") for a in sys.argv[1:]):
        sys.argv.append("hydra.job.name=verify")  # the log is verify.log, not Hydra's name for this file, __main__.log
    main()
