"""The violation of one target over a 2-D slice of the state space (docs/check.md's figure).

The slice passes through a base state (a counterexample, else the state of least margin found), varying two
coordinates over the check's box; the margin is drawn where the state is a member (a state the filter must
handle), the rest greyed out; the zero contour of the margin and of the target's boundary value are drawn, and
the counterexamples that lie near the slice are marked.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import rta_service._x64  # noqa: F401
from rta_service.analysis.targets import targets_for


def slice_values(targets, k: int, base, i: int, j: int, lo_i, hi_i, lo_j, hi_j, size: int = 121):
    """``(xi, xj, margin, boundary, member)`` on a ``size × size`` grid of coordinates ``i``, ``j`` through ``base``."""
    xi, xj = np.linspace(lo_i, hi_i, size), np.linspace(lo_j, hi_j, size)
    XI, XJ = np.meshgrid(xi, xj)
    X = np.repeat(np.asarray(base, np.float64)[None], size * size, axis=0)
    X[:, i], X[:, j] = XI.ravel(), XJ.ravel()

    def at(x):
        m, _ = targets.margins(x)
        mem = targets.members(x)
        return m[k], targets.boundary(x)[k], jnp.all(jnp.isfinite(mem) & (mem >= 0))

    m, b, mem = (np.asarray(v).reshape(size, size) for v in jax.jit(jax.vmap(at))(jnp.asarray(X)))
    return xi, xj, m, b, mem


def write_slice_figure(path: Path, filt, report, *, target: str | None = None, axes=(0, 1), labels=None,
                       check_kwargs: dict | None = None, size: int = 121, zoom: float = 1.0) -> Path:
    """Draw the margin of ``target`` (default: the first with a counterexample, else the first) over the slice
    of coordinates ``axes`` through the worst state the ``report`` found (the whole box, or ``1/zoom`` of it
    centred there, for features much smaller than the box); returns the path written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kw = dict(check_kwargs or {})
    targets = targets_for(filt, kw.get("p"), dt=kw.get("dt"), domain=kw.get("domain"), shared=kw.get("shared", ()),
                          team=kw.get("team"), only=kw.get("only"))
    names = list(targets.names)
    if target is None:
        target = report.counterexamples[0].constraint if report.counterexamples else names[0]
    if target not in names:
        raise ValueError(f"no target {target!r} in the check; targets: {names}")
    k = names.index(target)
    cex = [c for c in report.counterexamples if c.constraint == target]
    i, j = axes
    low, high = np.asarray(report.coverage["region"]["low"]), np.asarray(report.coverage["region"]["high"])
    least = report.targets[target]["least_margin_state"]
    # through the worst counterexample, else the least margin found, else (no member state at all) the box's centre
    base = np.asarray(cex[0].state if cex else least if least is not None else (low + high) / 2, np.float64)
    if not zoom >= 1.0:
        raise ValueError(f"zoom must be >= 1 (1: the whole box), got {zoom!r}")
    half = (high - low) / (2.0 * zoom)
    lo = np.maximum(low, np.minimum(base - half, high - 2 * half))
    hi = np.minimum(high, lo + 2 * half)
    xi, xj, m, b, mem = slice_values(targets, k, base, i, j, lo[i], hi[i], lo[j], hi[j], size)
    shown = np.where(mem & np.isfinite(m), m, np.nan)
    finite = shown[np.isfinite(shown)]
    # negative margins in full, positive ones up to their 95th percentile (the barrier rows grow without bound
    # near a wall, which would wash the rest out)
    top = float(np.percentile(finite, 95)) if finite.size else 1.0
    bottom = float(finite.min()) if finite.size else -1.0
    norm = matplotlib.colors.TwoSlopeNorm(vmin=min(bottom, -1e-3 * max(top, 1e-12)), vcenter=0.0,
                                          vmax=max(top, 1e-12))
    fig, ax = plt.subplots(figsize=(6.4, 4.8), dpi=100)
    ax.pcolormesh(xi, xj, np.where(mem, np.nan, 0.0), cmap="Greys", vmin=-1, vmax=3, shading="auto")
    im = ax.pcolormesh(xi, xj, shown, cmap="RdBu", norm=norm, shading="auto")
    fig.colorbar(im, ax=ax, extend="max", label=f"margin of {target} (< 0: not invariant)")
    if np.any(np.isfinite(shown)) and np.nanmin(shown) < 0 < np.nanmax(shown):
        ax.contour(xi, xj, shown, levels=[0.0], colors="k", linewidths=1.2)
    if np.all(np.isfinite(b)) and b.min() < 0 < b.max():
        ax.contour(xi, xj, b, levels=[0.0], colors="k", linestyles="--", linewidths=0.8)
    for c in cex:
        s = np.asarray(c.state)
        off = np.delete(np.abs(s - base) / np.maximum(np.asarray(high) - np.asarray(low), 1e-300), [i, j])
        if off.size == 0 or off.max() < 0.02:
            ax.plot(s[i], s[j], "kx", ms=8)
    names_x = labels or [f"x[{n}]" for n in range(len(base))]
    ax.set_xlabel(names_x[i])
    ax.set_ylabel(names_x[j])
    ax.set_title(f"{report.verdict.split(':')[0]}: {target}\n(grey: not a state the filter must handle; "
                 f"dashed: h = 0; solid: margin = 0; x: counterexamples)", fontsize=8)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
