"""Every figure the project draws, as PNG bytes (written atomically by the caller) or a matplotlib Figure.

Figures are built with matplotlib's object-oriented API (``matplotlib.figure.Figure``), which needs no pyplot state
and no global backend: nothing here changes matplotlib's configuration at import.
"""

from __future__ import annotations

import io

import torch
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure
from matplotlib.patches import Patch, Rectangle


def png_bytes(fig: Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    return buf.getvalue()


def save_figure(fig: Figure, path, logger=None, tag: str | None = None):
    """Render ``fig`` once: its PNG written atomically to ``path`` and, with a logger, the same image to TensorBoard
    under ``tag`` (its ``add_figure`` would render the figure a second time)."""
    from matplotlib.image import imread

    from cocktail.io import save_bytes

    png = png_bytes(fig)
    if logger is not None:
        logger.experiment.add_image(tag, imread(io.BytesIO(png), format="png"), dataformats="HWC")
    return save_bytes(png, path)


def control_signals(signals: dict[str, torch.Tensor], title: str) -> Figure:
    """Fig. 3 of the paper: ``u(t) / u_max`` of several controllers from one initial state."""
    fig = Figure(figsize=(7, 3))
    ax = fig.subplots()
    for label, u in signals.items():
        ax.plot(u.numpy(), label=label)
    ax.set_xlabel("step t")
    ax.set_ylabel("u(t) / u_max")
    ax.set_title(title)
    ax.legend()
    return fig


def _safe_box(ax, low: torch.Tensor, high: torch.Tensor) -> None:
    if torch.isfinite(low).all() and torch.isfinite(high).all():
        ax.add_patch(Rectangle(low.tolist(), *(high - low).tolist(), fill=False, ls="--", color="k", label="X"))


def phase_portrait(paths: list[torch.Tensor], path_safe: list[bool], states: torch.Tensor, safe: torch.Tensor,
                   safe_low: torch.Tensor, safe_high: torch.Tensor, names: list[str], title: str) -> Figure:
    """Trajectories in the first two state dimensions, initial states marked safe / unsafe."""
    fig = Figure(figsize=(5, 5))
    ax = fig.subplots()
    for path, ok in zip(paths, path_safe, strict=True):
        ax.plot(path[:, 0].numpy(), path[:, 1].numpy(), lw=0.6, color="tab:green" if ok else "tab:red", alpha=0.6)
    ax.scatter(states[safe, 0], states[safe, 1], s=6, c="tab:green", label="safe initial state")
    ax.scatter(states[~safe, 0], states[~safe, 1], s=10, c="tab:red", marker="x", label="unsafe initial state")
    _safe_box(ax, safe_low[:2], safe_high[:2])
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=7)
    return fig


def reach_sets(simulated: torch.Tensor | None, hulls: list[tuple[torch.Tensor, torch.Tensor]], names: list[str],
               title: str) -> Figure:
    """Simulated trajectories (grey) and the box hull of the reachable set at every step (blue)."""
    fig = Figure(figsize=(5, 4))
    ax = fig.subplots()
    for path in ([] if simulated is None else simulated[:300]):
        ax.plot(path[:, 0], path[:, 1], lw=0.3, color="tab:gray", alpha=0.5)
    for lo, hi in hulls:
        ax.add_patch(Rectangle((lo[0].item(), lo[1].item()), (hi - lo)[0].item(), (hi - lo)[1].item(),
                               fill=False, color="tab:blue", lw=0.7))
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    ax.set_title(title)
    ax.autoscale()
    return fig


def partition(lo: torch.Tensor, hi: torch.Tensor, certified: torch.Tensor, falsified: torch.Tensor,
              states: torch.Tensor, names: list[str], title: str) -> Figure:
    """A 2-D partition of X0 into boxes: certified (green), falsified (red), undecided (grey); states as dots."""
    fig = Figure(figsize=(5, 5))
    ax = fig.subplots()
    colours = [("tab:green", "certified"), ("tab:red", "falsified"), ("tab:gray", "undecided")]
    status = torch.where(certified, 0, torch.where(falsified, 1, 2))
    corners = torch.stack([lo[:, :2], torch.stack([hi[:, 0], lo[:, 1]], -1), hi[:, :2],
                           torch.stack([lo[:, 0], hi[:, 1]], -1)], 1)  # [K, 4, 2], one polygon per box
    ax.add_collection(PolyCollection(corners.numpy(), facecolors=[colours[i][0] for i in status.tolist()],
                                     edgecolors="white", linewidths=0.2, alpha=0.6))
    dots = ax.scatter(states[:, 0], states[:, 1], s=3, c="k", label="evaluation state")
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    ax.set_title(title)
    ax.legend(handles=[dots, *(Patch(facecolor=c, alpha=0.6, label=k) for c, k in colours)], loc="upper right",
              fontsize=7)
    ax.autoscale()
    return fig


def grid_image(cells: torch.Tensor, extent: list[float], names: list[str], title: str, cmap: str = "Greens",
               vmax: float = 1.5) -> Figure:
    """A 2-D grid of cell values (an invariant set, a safe-region map) over ``extent = [x0, x1, y0, y1]``."""
    fig = Figure(figsize=(4.5, 4.5))
    ax = fig.subplots()
    ax.imshow(cells.T.numpy(), origin="lower", extent=extent, cmap=cmap, vmin=0, vmax=vmax)
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    ax.set_title(title)
    return fig


def slice_grid(low: torch.Tensor, high: torch.Tensor, cells: int = 60) -> tuple[torch.Tensor, list[float]]:
    """States on a ``cells x cells`` grid over the first two dimensions of the box, the others at its centre:
    ``[cells, cells, n]`` and the extent ``[x0, x1, y0, y1]``."""
    xs = torch.linspace(low[0].item(), high[0].item(), cells)
    ys = torch.linspace(low[1].item(), high[1].item(), cells)
    grid = ((low + high) / 2).expand(cells, cells, -1).clone()
    grid[..., 0], grid[..., 1] = xs[:, None], ys[None, :]
    return grid, [xs[0].item(), xs[-1].item(), ys[0].item(), ys[-1].item()]


def maps(values: dict[str, torch.Tensor], extent: list[float], names: list[str], title: str, cmap: str = "coolwarm",
         vmin: float | None = None, vmax: float | None = None) -> Figure:
    """One heat map per entry of ``values`` (each ``[cells, cells]`` over a 2-D slice), side by side."""
    fig = Figure(figsize=(4.0 * len(values), 3.4), layout="constrained")
    axes = fig.subplots(1, len(values), squeeze=False)[0]
    for ax, (label, v) in zip(axes, values.items(), strict=True):
        image = ax.imshow(v.T.numpy(), origin="lower", extent=extent, cmap=cmap, vmin=vmin, vmax=vmax,
                          aspect="auto")
        ax.set_title(label, fontsize=9)
        ax.set_xlabel(names[0])
        ax.set_ylabel(names[1])
        fig.colorbar(image, ax=ax, fraction=0.046)
    fig.suptitle(title, fontsize=10)
    return fig
