"""Entry point: ``python -m cocktail.main system=S [stage=...]``; the stages live in :mod:`cocktail.stages`,
their scheduling in :mod:`cocktail.schedule`."""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from cocktail.cli import check_group_options, plain_errors
from cocktail.config import register

register()


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> None:
    from cocktail.schedule import run  # here, not above: --help and --cfg print without importing torch (5 s)

    with plain_errors("cocktail.main"):
        run(cfg, Path(HydraConfig.get().runtime.output_dir))


if __name__ == "__main__":
    with plain_errors("cocktail.main"):
        check_group_options(sys.argv[1:])
    main()
