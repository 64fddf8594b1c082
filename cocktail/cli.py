"""Command-line helpers shared by the entry points (``cocktail.main``, ``cocktail.verify``): options checked before
Hydra composes, and the project's own errors as one line."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from pathlib import Path

from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import ChoiceSweep

from cocktail.config import ConfigError
from cocktail.io import ArtefactError

log = logging.getLogger("cocktail")
CONF = Path(__file__).resolve().parent.parent / "conf"


def config_dirs(argv: list[str]) -> list[Path] | None:
    """The config dirs a command line composes from (conf/, --config-dir, hydra.searchpath), or None when one of
    them is not a plain directory (a package path): then Hydra alone can tell which options exist."""
    dirs = [CONF]
    for i, arg in enumerate(argv):
        if arg in ("--config-dir", "-cd") and i + 1 < len(argv):
            dirs.append(Path(argv[i + 1]))
        elif arg.startswith("--config-dir="):
            dirs.append(Path(arg.split("=", 1)[1]))
        elif arg.startswith("hydra.searchpath="):
            for entry in arg.split("=", 1)[1].strip("[]").split(","):
                if not entry.startswith("file://"):
                    return None
                dirs.append(Path(entry.removeprefix("file://")))
    return dirs


def check_group_options(argv: list[str]) -> None:
    """Refuse ``group=option`` overrides naming an option no config dir has, listing the options that exist
    (Hydra's own message names neither for list-valued groups such as ``expert=[...]``)."""
    dirs = config_dirs(argv)
    if dirs is None:
        return
    candidates = [a for a in argv if "=" in a and not a.startswith("-") and not a.startswith("hydra")]
    try:
        overrides = OverridesParser.create().parse_overrides(candidates)
    except Exception:  # a syntax error: Hydra reports it itself
        return
    for override in overrides:
        group = override.key_or_group
        folders = [d / group for d in dirs if (d / group).is_dir()]
        if not folders or override.is_delete():
            continue
        value = override.value()
        for choice in value.list if isinstance(value, ChoiceSweep) else [value]:
            if isinstance(choice, list):  # Hydra would compose [a, a] into one entry without a word
                twice = sorted({o for o in choice if isinstance(o, str) and choice.count(o) > 1})
                if twice:
                    raise ConfigError(f"{group}=[{','.join(map(str, choice))}]: names {', '.join(twice)} "
                                      "more than once; each option may appear once")
            for option in choice if isinstance(choice, list) else [choice]:
                if isinstance(option, str) and not any((f / f"{option}.yaml").is_file() for f in folders):
                    existing = sorted({p.stem for f in folders for p in f.glob("*.yaml")})
                    raise ConfigError(f"{group}={option}: there is no {group} {option!r}; the options are "
                                      f"{', '.join(existing)}")


@contextlib.contextmanager
def plain_errors(command: str):
    """The project's own errors as one line and exit status 1 (the full traceback with HYDRA_FULL_ERROR=1); Ctrl-C
    as a hint to resume."""
    try:
        yield
    except (ConfigError, ArtefactError) as e:
        if os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        if logging.getLogger().handlers:  # a run's log file (Hydra's); before Hydra, stderr alone
            log.error("%s: %s", type(e).__name__, e)
        print(f"{command}: error: {e}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print(f"\n{command}: interrupted; re-run the same command to resume (finished stages and training "
              "checkpoints are kept)", file=sys.stderr)
        sys.exit(130)
