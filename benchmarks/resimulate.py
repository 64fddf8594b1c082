"""Independent re-simulation of a run's exported controllers on fresh initial states.

    python benchmarks/resimulate.py RUN_DIR [RUN_DIR ...] [--states 5000] [--seed 777]

Reads ``controllers/*.onnx`` (run in onnxruntime, not the torch modules) and the run's ``.hydra/config.yaml``, and
closes the loop with a plain torch loop over the plant's dynamics function (not the TorchRL env): a check, by
another path, that the numbers in results.json survive on states no stage has seen. Writes
``RUN_DIR/resimulation.json`` and prints S_r / e per controller; with several run dirs, the mean ± std over them.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import numpy as np
import onnxruntime
import torch
from hydra.utils import get_method
from omegaconf import OmegaConf


def resimulate(run_dir: Path, n: int, seed: int) -> dict:
    cfg = OmegaConf.load(run_dir / ".hydra" / "config.yaml")
    system = cfg.system
    dynamics = get_method(system.dynamics)
    params = {k: float(v) for k, v in system.params.items()}
    tensor = lambda v: torch.tensor(list(v), dtype=torch.float32)  # noqa: E731
    lo, hi = tensor(system.init.low), tensor(system.init.high)
    safe_lo, safe_hi, dist = tensor(system.safe.low), tensor(system.safe.high), tensor(system.disturbance)
    g = torch.Generator().manual_seed(seed)
    s0 = lo + (hi - lo) * torch.rand((n, len(lo)), generator=g)
    noise = (2 * torch.rand((system.horizon, n, len(lo)), generator=g) - 1) * dist
    out = {}
    for path in sorted((run_dir / "controllers").glob("*.onnx")):
        session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        s, alive, energy = s0.clone(), torch.ones(n, dtype=torch.bool), torch.zeros(n)
        for t in range(system.horizon):
            u = torch.from_numpy(session.run(None, {"state": s.numpy().astype(np.float32)})[0])
            s = dynamics(s, u, float(system.tau), **params) + noise[t]
            energy += alive * u.abs().sum(-1)
            alive &= ((s >= safe_lo) & (s <= safe_hi)).all(-1) & torch.isfinite(s).all(-1)
            s = torch.nan_to_num(s)
        e = energy[alive].mean().item() if alive.any() else float("nan")
        out[path.stem] = {"safe_rate": alive.float().mean().item(), "energy": e,
                          "energy_normalised": e / system.energy_unit if system.get("energy_unit") else None}
    return {"system": system.name, "seed": int(cfg.seed), "states": n, "state_seed": seed, "controllers": out}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--states", type=int, default=5000)
    parser.add_argument("--seed", type=int, default=777)
    args = parser.parse_args()
    torch.set_num_threads(1)
    results = []
    for run in args.runs:
        r = resimulate(run, args.states, args.seed)
        (run / "resimulation.json").write_text(json.dumps(r, indent=2) + "\n")
        results.append(r)
    names = sorted({k for r in results for k in r["controllers"]})
    print(f"| controller | S_r % ({args.states} fresh states, {len(results)} runs) | e |\n|---|---|---|")
    for name in names:
        rows = [r["controllers"][name] for r in results if name in r["controllers"]]
        ek = "energy_normalised" if rows[0]["energy_normalised"] is not None else "energy"

        def cell(key, scale=1.0):
            v = [scale * x[key] for x in rows if x[key] is not None]
            return f"{statistics.mean(v):.2f}" + (f" ± {statistics.stdev(v):.2f}" if len(v) > 1 else "")
        print(f"| {name} | {cell('safe_rate', 100)} | {cell(ek)} |")


if __name__ == "__main__":
    main()
