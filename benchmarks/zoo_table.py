"""The shipped zoo's cards as one markdown table (docs/experts.md): recipe, kept snapshot and validation metrics.

    python benchmarks/zoo_table.py

The metrics are the cards' own, measured on the validation states (eval.validation_seed, 500 states); the
evaluation-set figures are in docs/results.md. L is the product of the actor's spectral norms divided by u_max.
"""

from __future__ import annotations

import json

from cocktail.config import ZOO


def row(card: dict) -> str:
    arch, train, ev = card["architecture"], card["train"], card["evaluation"]
    snapshot = card["training"].get("snapshot")
    kept = "last" if snapshot is None else (
        f"{snapshot['frames']} (target {train['snapshot']['safe_rate']}"
        + (f", shared with {train['snapshot']['complement']} {100 * snapshot['shared_failures']:.1f}%"
           if train["snapshot"].get("complement") else "") + ")")
    u_max = max(abs(u) for u in arch["out_scale"])
    return (f"| {card['system']} | {card['name']} | {'x'.join(map(str, arch['hidden']))} {arch['activation']} | "
            f"{train['reward']} | {train['seed']} | {train['total_frames']} | {kept} | "
            f"{100 * ev['safe_rate']:.1f} | {ev['energy']:.1f} | {ev['lipschitz'] / u_max:.1f} |")


if __name__ == "__main__":
    print("| system | expert | actor | reward weights | seed | frames | snapshot kept | S_r % | e | L / u_max |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for path in sorted(ZOO.glob("*/*.json")):
        print(row(json.loads(path.read_text())))
