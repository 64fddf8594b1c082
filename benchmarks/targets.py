"""The open issues' quality targets, checked on every results.json under the given dirs, seed by seed.

    python benchmarks/targets.py outputs/sweep_default outputs/sweep_lqr

Prints one markdown table per target: per system and expert pair, the value on each seed and whether it holds
(S_r in points of %, e in the results' energy unit; "A >= B - 0.2" means S_r(A) >= S_r(B) - 0.2 pt). Where a run
dir also holds ``resimulation.json`` (``benchmarks/resimulate.py``: the exported files on fresh states) and
``verification.json``, the proof and mixture targets (issues 25, 26) are checked on those fresh-state figures.
"""

from __future__ import annotations

import json
import math
import sys
from collections import defaultdict
from pathlib import Path

# The paper's Table I, A_W and kappa* S_r (issue 13's targets; the 3-D row holds for the released step, threed_release,
# and is also the target on the printed threed).
PAPER = {"oscillator": (98.0, 98.8), "threed": (98.2, 99.0), "threed_release": (98.2, 99.0), "cartpole": (99.0, 98.6)}
TOL = 1e-4  # in points: safe rates are float32 means (0.988 is stored as 0.98799998), one state is 0.2 points


def sr(entry, setting="clean"):
    return 100 * entry[setting]["safe_rate"]


def energy(results, entry, setting="clean"):
    key = "energy_normalised" if "energy_normalised" in entry[setting] else "energy"
    return entry[setting][key]


def checks(r: dict) -> dict[str, tuple[str, bool]]:
    """name -> (what was measured, whether the target holds) for one run."""
    m = r["methods"]
    experts = {k: v for k, v in m.items() if k.startswith("expert:")}
    out = {}
    if "kappa_star" in m:
        k = m["kappa_star"]
        best = max(experts, key=lambda n: sr(experts[n]))
        out["12: S_r(κ*) >= best expert - 0.2, >= A_W - 0.2"] = (
            f"{sr(k):.1f} vs {sr(experts[best]):.1f} / {sr(m['A_W']):.1f}",
            sr(k) >= sr(experts[best]) - 0.2 - TOL and sr(k) >= sr(m["A_W"]) - 0.2 - TOL)
        close = [n for n in experts if abs(sr(experts[n]) - sr(k)) <= 1.0 + TOL]
        e_k = energy(r, k)
        out["12: e(κ*) < e(experts within 1 pt)"] = (
            f"{e_k:.2f} vs " + (", ".join(f"{energy(r, experts[n]):.2f}" for n in close) or "none"),
            all(e_k < energy(r, experts[n]) for n in close))
        for attack in ("fgsm@0.1", "safety@0.1"):
            out[f"12: {attack}: S_r(κ*) >= S_r(κ_D)"] = (f"{sr(k, attack):.1f} vs {sr(m['kappa_D'], attack):.1f}",
                                                          sr(k, attack) >= sr(m["kappa_D"], attack) - TOL)
        lk = k["lipschitz"].get("spectral_product_normalised")
        ld = m["kappa_D"]["lipschitz"].get("spectral_product_normalised")
        out["12: normalised L(κ*) < L(κ_D)"] = (f"{lk:.2f} vs {ld:.2f}", lk < ld)
        attacks = r["attacks"]
        worst = lambda e: min(sr(e, a) for a in attacks)  # noqa: E731
        out["17: worst case over attacks κ* >= κ_D"] = (f"{worst(k):.1f} vs {worst(m['kappa_D']):.1f}",
                                                       worst(k) >= worst(m["kappa_D"]) - TOL)
        if "direct" in m:
            d = m["direct"]
            out["17: κ* within 0.3 pt and 10% e of direct"] = (
                f"{sr(k):.1f} / {e_k:.2f} vs {sr(d):.1f} / {energy(r, d):.2f}",
                sr(k) >= sr(d) - 0.3 - TOL and e_k <= 1.1 * energy(r, d))
    if any(n.startswith("expert:paper_") for n in m) and {"A_W", "A_S", "kappa_star"} <= set(m):
        out.update(paper_checks(r))
    if "A_W" in m:
        a = m["A_W"]
        rivals = {**experts, **({"A_S": m["A_S"]} if "A_S" in m else {})}
        top = max(sr(v) for v in rivals.values())
        out["16: S_r(A_W) >= max(A_S, best expert) - 0.2"] = (f"{sr(a):.1f} vs {top:.1f}", sr(a) >= top - 0.2 - TOL)
        close = [n for n, v in rivals.items() if abs(sr(v) - sr(a)) <= 0.5 + TOL]
        out["16: e(A_W) <= e(those within 0.5 pt)"] = (
            f"{energy(r, a):.2f} vs " + (", ".join(f"{energy(r, rivals[n]):.2f}" for n in close) or "none"),
            all(energy(r, a) <= energy(r, rivals[n]) + 1e-9 for n in close))
    return out


# issue 26's probe: a 2x64 tanh MLP trained through the closed loop, fresh states (S_r %, e)
PROBE = {"oscillator": (98.60, 62.2), "threed": (87.60, 12.5), "cartpole": (100.00, 29.9)}


def fresh_checks(r: dict, run: Path) -> dict[str, tuple[str, bool]]:
    """Issues 25 and 26, on the exported controllers re-simulated on fresh states and on the run's certificates."""
    fresh = {k: (100 * v["safe_rate"], math.nan if v["energy"] is None else v["energy"])  # null: nothing safe
             for k, v in json.loads((run / "resimulation.json").read_text())["controllers"].items()}
    proofs = run / "verification.json"
    proofs = json.loads(proofs.read_text())["controllers"] if proofs.is_file() else {}
    system, out = r["system"], {}
    k_sr, k_e = fresh["kappa_star"]
    cert = proofs.get("kappa_star", {}).get("certified", {})
    if "certified_fraction_of_X0" in cert:
        share = 100 * cert["certified_fraction_of_X0"]
        if system == "cartpole":
            out["25: cartpole κ* certified >= 95, S_r >= 99.5, e <= 82"] = (
                f"{share:.1f} / {k_sr:.2f} / {k_e:.1f}", share >= 95 and k_sr >= 99.5 - TOL and k_e <= 82)
        else:
            out["25: certified share >= κ*'s fresh S_r - 1.5"] = (f"{share:.2f} vs {k_sr:.2f}",
                                                                  share >= k_sr - 1.5 - TOL)
        attacked = cert.get("under_attack", {}).get("0.05")
        if attacked is not None and system in ("oscillator", "threed_release", "cartpole"):
            a = 100 * attacked["certified_fraction_of_X0"]
            out["25: certified at eps 0.05 >= clean - 5"] = (f"{a:.1f} vs {share:.1f}", a >= share - 5 - TOL)
    teacher = r["selected"].get("teacher", "A_W")
    mixture = teacher == "A_W_grad" or r["selected"].get("A_W") == "ppo"
    m_sr, m_e = fresh[teacher]
    rivals = {k: v for k, v in fresh.items() if k.startswith("expert_") or k == "A_S"}
    top = max(v[0] for v in rivals.values())
    out["26: the teacher is a mixture, S_r >= max(A_S, best expert) - 0.2"] = (
        f"{teacher} {m_sr:.2f} vs {top:.2f}", mixture and m_sr >= top - 0.2 - TOL)
    close = {k: v for k, v in {**rivals, "A_W": fresh["A_W"]}.items() if k != teacher and abs(v[0] - m_sr) <= 0.5 + TOL}
    out["26: e(teacher) <= e(candidates within 0.5 pt)"] = (
        f"{m_e:.1f} vs " + (", ".join(f"{k} {v[1]:.1f}" for k, v in close.items()) or "none"),
        all(m_e <= v[1] + 1e-9 for v in close.values()))
    if "direct" in fresh and system in PROBE:
        p_sr, p_e = PROBE[system]
        d_sr, d_e = fresh["direct"]
        out["26: direct within 0.3 pt and 10% e of the probe"] = (f"{d_sr:.2f} / {d_e:.1f} vs {p_sr} / {p_e}",
                                                                   d_sr >= p_sr - 0.3 - TOL and d_e <= 1.1 * p_e)
    goal = {"threed": (87.3, 13.5), "cartpole": (100.0, 40.0)}.get(system)
    if goal is not None:
        out[f"26: κ* >= {goal[0]} at e <= {goal[1]}"] = (f"{k_sr:.2f} / {k_e:.1f}",
                                                         k_sr >= goal[0] - TOL and k_e <= goal[1])
    return out


def paper_checks(r: dict) -> dict[str, tuple[str, bool]]:
    """Issue 13's targets, for runs with the paper's expert pairs."""
    m = r["methods"]
    experts = {k: v for k, v in m.items() if k.startswith("expert:")}
    a, s, k = m["A_W"], m["A_S"], m["kappa_star"]
    best_expert = max(sr(v) for v in experts.values())
    best_any = max(sr(v) for v in m.values())
    paper_aw, paper_k = PAPER[r["system"]]
    e_k = energy(r, k)
    return {
        "13: S_r(A_W) >= best expert + 8": (f"{sr(a):.1f} vs {best_expert:.1f}", sr(a) >= best_expert + 8 - TOL),
        "13: S_r(A_W) >= paper's A_W or best S_r - 0.3": (
            f"{sr(a):.1f} vs {paper_aw} / {best_any:.1f}", sr(a) >= min(paper_aw, best_any - 0.3) - TOL),
        "13: S_r(κ*) >= paper's κ* or best S_r - 0.3": (
            f"{sr(k):.1f} vs {paper_k} / {best_any:.1f}", sr(k) >= min(paper_k, best_any - 0.3) - TOL),
        "13: S_r(A_S) < S_r(A_W)": (f"{sr(s):.1f} vs {sr(a):.1f}", sr(s) < sr(a) - TOL),
        "13: e(κ*) < e(each expert)": (
            f"{e_k:.2f} vs " + ", ".join(f"{energy(r, v):.2f}" for v in experts.values()),
            all(e_k < energy(r, v) for v in experts.values())),
    }


def main(roots: list[Path]) -> None:
    table = defaultdict(lambda: defaultdict(list))  # target -> (system, pair) -> [(seed, text, ok)]
    for root in roots:
        for path in sorted(root.rglob("results.json")):
            r = json.loads(path.read_text())
            pair = ",".join(n.removeprefix("expert:") for n in r["methods"] if n.startswith("expert:"))
            found = checks(r)
            if (path.parent / "resimulation.json").is_file():
                found.update(fresh_checks(r, path.parent))
            for name, (text, ok) in found.items():
                table[name][(r["system"], pair)].append((r["seed"], text, ok))
    for name, rows in table.items():
        print(f"\n**{name}**\n\n| system | experts | per seed (value: held?) | held on |\n|---|---|---|---|")
        for (system, pair), seeds in sorted(rows.items()):
            cells = "; ".join(f"s{seed}: {text} {'✓' if ok else '✗'}" for seed, text, ok in sorted(seeds))
            print(f"| {system} | {pair} | {cells} | {sum(ok for *_, ok in seeds)}/{len(seeds)} |")


if __name__ == "__main__":
    main([Path(p) for p in sys.argv[1:]])
