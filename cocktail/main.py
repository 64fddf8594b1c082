"""Entry point: ``python -m cocktail.main system=S [stage=...]``; the stages live in :mod:`cocktail.stages`."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from cocktail.config import ConfigError, register
from cocktail.io import ArtefactError
from cocktail.stages import run

register()
log = logging.getLogger("cocktail")


@contextlib.contextmanager
def plain_errors(command: str):
    """The project's own errors as one line and exit status 1 (the full traceback with HYDRA_FULL_ERROR=1); Ctrl-C
    as a hint to resume."""
    try:
        yield
    except (ConfigError, ArtefactError) as e:
        if os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        log.error("%s: %s", type(e).__name__, e)
        print(f"{command}: error: {e}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print(f"\n{command}: interrupted; re-run the same command to resume (finished stages and training "
              "checkpoints are kept)", file=sys.stderr)
        sys.exit(130)


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> None:
    with plain_errors("cocktail.main"):
        run(cfg, Path(HydraConfig.get().runtime.output_dir))


if __name__ == "__main__":
    main()
