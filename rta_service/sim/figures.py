"""Figures in the style of the paper's Figure 3: unsafe red, safe green, boundary black dashed."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from rta_service.zoo import cwh  # noqa: E402

SAFE, UNSAFE = "#c8f0c8", "#f5c0c0"


def _shade(ax, lo, hi, bound, unsafe_above: bool, horizontal=True):
    """Shade the two sides of ``bound`` between ``lo`` and ``hi``; dashed boundary."""
    span = (ax.axhspan, ax.axhline) if horizontal else (ax.axvspan, ax.axvline)
    a, b = (UNSAFE, SAFE) if not unsafe_above else (SAFE, UNSAFE)
    span[0](lo, bound, color=a, zorder=0)
    span[0](bound, hi, color=b, zorder=0)
    span[1](bound, color="k", ls="--", lw=1.2, zorder=1)


def _agent_lines(ax, t, Y, agents):
    for i, a in enumerate(agents):
        ax.plot(t, Y[:, i], lw=1.3, label=a, color=f"C{i % 10}")


def inspection_figure(res, path: Path, title: str = "") -> Path:
    N = len(res.agents)
    t = res.t
    X = res.xs[:, : 6 * N].reshape(-1, N, 6)
    P, V, th = X[:, :, :3], X[:, :, 3:], res.xs[:, 6 * N]
    r = np.linalg.norm(P, axis=2)
    dd = np.linalg.norm(P[:, :, None] - P[:, None], axis=3) + np.diag(np.full(N, np.inf))[None]
    dmin = dd.min(axis=2)
    speed = np.linalg.norm(V, axis=2)
    e = -np.stack([np.cos(th), np.sin(th), np.zeros_like(th)], axis=1)
    cosang = np.einsum("tnk,tk->tn", P, e) / np.maximum(r, 1e-12)
    ang = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
    fig, axs = plt.subplots(4, 2, figsize=(12, 14))
    axs = axs.ravel()

    ax = axs[0]
    _shade(ax, 0, max(r.max() * 1.05, 20), cwh.R_COLLIDE, unsafe_above=False)
    _agent_lines(ax, t, r, res.agents)
    ax.set(yscale="log", ylim=(1, r.max() * 1.2), title="(a) Chief collision avoidance", xlabel="time [s]",
           ylabel="distance to chief ‖p‖ [m]")
    ax.legend(loc="upper right", fontsize=8)

    ax = axs[1]
    _shade(ax, 0, max(dmin.max() * 1.05, 20), 2 * 5.0, unsafe_above=False)
    _agent_lines(ax, t, dmin, res.agents)
    ax.set(yscale="log", ylim=(1, dmin.max() * 1.2), title="(b) Deputy collision avoidance", xlabel="time [s]",
           ylabel="distance to nearest deputy [m]")

    ax = axs[2]
    rr = np.linspace(0, r.max() * 1.05, 200)
    lim = cwh.V0 + cwh.V1 * rr
    top = max(speed.max(), lim.max()) * 1.1
    ax.fill_between(rr, lim, top, color=UNSAFE, zorder=0)
    ax.fill_between(rr, 0, lim, color=SAFE, zorder=0)
    ax.plot(rr, lim, "k--", lw=1.2)
    for i, a in enumerate(res.agents):
        ax.plot(r[:, i], speed[:, i], lw=1.3, color=f"C{i % 10}", label=a)
    ax.set(xlim=(0, rr[-1]), ylim=(0, top), title="(c) Dynamic speed constraint", xlabel="distance to chief ‖p‖ [m]",
           ylabel="speed ‖v‖ [m/s]")

    ax = axs[3]
    half = np.degrees(cwh.SUN_HALF_ANGLE)
    _shade(ax, 0, 180, half, unsafe_above=False)
    _agent_lines(ax, t, ang, res.agents)
    ax.set(ylim=(0, 180), title="(d) Sun avoidance", xlabel="time [s]", ylabel="angle to sun vector [deg]")

    for k, axis in enumerate("xyz"):
        ax = axs[4 + k]
        vmax = cwh.V_MAX
        ax.axhspan(-vmax, vmax, color=SAFE, zorder=0)
        ax.axhspan(vmax, vmax * 1.3, color=UNSAFE, zorder=0)
        ax.axhspan(-vmax * 1.3, -vmax, color=UNSAFE, zorder=0)
        ax.axhline(vmax, color="k", ls="--", lw=1.2)
        ax.axhline(-vmax, color="k", ls="--", lw=1.2)
        _agent_lines(ax, t, V[:, :, k], res.agents)
        ax.set(ylim=(-vmax * 1.3, vmax * 1.3), title=f"({'efg'[k]}) Velocity limit, {axis}", xlabel="time [s]",
               ylabel=f"v{axis} [m/s]")

    ax = axs[7]
    ax.axhspan(-1, 1, color=SAFE, zorder=0)
    ax.axhspan(1, 1.3, color=UNSAFE, zorder=0)
    ax.axhspan(-1.3, -1, color=UNSAFE, zorder=0)
    ax.axhline(1, color="k", ls="--", lw=1.2)
    ax.axhline(-1, color="k", ls="--", lw=1.2)
    for i, a in enumerate(res.agents):
        for k, ls in enumerate(("-", "--", ":")):
            ax.plot(t[:-1], res.us[:, i, k], ls=ls, lw=0.9, color=f"C{i % 10}")
    ax.plot([], [], "k-", label="Fx")
    ax.plot([], [], "k--", label="Fy")
    ax.plot([], [], "k:", label="Fz")
    ax.legend(loc="upper right", fontsize=8)
    ax.set(ylim=(-1.3, 1.3), title="(h) Actuation saturation (safe control)", xlabel="time [s]", ylabel="thrust [N]")
    for ax in axs:
        ax.grid(alpha=0.3)
    fig.suptitle(title or f"{N}-deputy inspection, explicit ASIF", fontsize=14)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def trajectories_3d(res, path: Path) -> Path:
    N = len(res.agents)
    X = res.xs[:, : 6 * N].reshape(-1, N, 6)
    fig = plt.figure(figsize=(8, 7))
    ax = fig.add_subplot(projection="3d")
    for i, a in enumerate(res.agents):
        ax.plot(X[:, i, 0], X[:, i, 1], X[:, i, 2], color=f"C{i % 10}", label=a)
        ax.scatter(*X[0, i, :3], color=f"C{i % 10}", marker="o", s=20)
    ax.scatter(0, 0, 0, color="k", marker="*", s=120, label="chief")
    ax.set(xlabel="x [m]", ylabel="y [m]", zlabel="z [m]", title="Deputy trajectories in Hill's frame")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def hocbf_figure(res, path: Path) -> Path:
    """Chief distance of the HOCBF variant (ψ0 = ‖p‖ − 10), zoomed at the boundary."""
    N = len(res.agents)
    P = res.xs[:, : 6 * N].reshape(-1, N, 6)[:, :, :3]
    r = np.linalg.norm(P, axis=2)
    fig, axs = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, (lo, hi, scale) in zip(axs, [(1, r.max() * 1.2, "log"), (8, 30, "linear")]):
        _shade(ax, lo, hi, cwh.R_COLLIDE, unsafe_above=False)
        _agent_lines(ax, res.t, r, res.agents)
        ax.set(yscale=scale, ylim=(lo, hi), xlabel="time [s]", ylabel="distance to chief ‖p‖ [m]")
        ax.grid(alpha=0.3)
    axs[0].set_title("HOCBF chief collision (ψ0 = ‖p‖ − 10, r = 2)")
    axs[1].set_title(f"zoom at the boundary: min ‖p‖ = {r.min():.3f} m")
    axs[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def generic_figure(res, path: Path, title: str = "") -> Path:
    """φ of every constraint over time (unsafe below 0), the states and the controls."""
    nc = len(res.names)
    cols = 2
    rows = -(-(nc + 2) // cols)
    fig, axs = plt.subplots(rows, cols, figsize=(12, 3.2 * rows))
    axs = axs.ravel()
    t = res.t
    for k, name in enumerate(res.names):
        ax = axs[k]
        y = res.phi[:, :, k]
        hi = max(y.max() * 1.1, 1e-3)
        _shade(ax, -0.1 * hi, hi, 0.0, unsafe_above=False)
        _agent_lines(ax, t, y, res.agents)
        ax.set(ylim=(-0.1 * hi, hi), title=f"{name}: φ (min {y.min():.4g})", xlabel="time [s]", ylabel="φ")
    ax = axs[nc]
    n, m = res.xs.shape[1], res.us.shape[2]
    axes = "xyz"[:m] if m <= 3 else [str(j) for j in range(m)]
    if n == 2 * m:  # [positions, velocities], as in the docking and integrator scenarios
        for j in range(m):
            ax.plot(t, res.xs[:, j], lw=1.4, color=f"C{j}", label=f"{axes[j]} [m]")
        ax2 = ax.twinx()
        for j in range(m):
            ax2.plot(t, res.xs[:, m + j], lw=0.9, ls="--", color=f"C{j}", label=f"v{axes[j]} [m/s]")
        ax.set(title="state: position (solid), velocity (dashed)", xlabel="time [s]", ylabel="position [m]")
        ax2.set_ylabel("velocity [m/s]")
        lines = ax.get_legend_handles_labels()
        lines2 = ax2.get_legend_handles_labels()
        ax.legend(lines[0] + lines2[0], lines[1] + lines2[1], fontsize=7, ncol=2)
    else:
        for j in range(n):
            ax.plot(t, res.xs[:, j], lw=1.2, label=f"x[{j}]")
        ax.set(title="state", xlabel="time [s]", ylabel="state")
        ax.legend(fontsize=7, ncol=2)
    ax = axs[nc + 1]
    unit = "thrust [N]" if res.scenario.startswith("docking") else "control"
    for j in range(m):
        ax.plot(t[:-1], res.us[:, 0, j], lw=1.0, color=f"C{j}", label=f"u{axes[j]} safe")
        ax.plot(t[:-1], res.u_des[:, 0, j], lw=0.8, ls=":", color=f"C{j}", label=f"u{axes[j]} desired")
    ax.set(title="controls: safe (solid), desired (dotted)", xlabel="time [s]", ylabel=unit)
    ax.legend(fontsize=7, ncol=2)
    for ax in axs[nc + 2 :]:
        ax.axis("off")
    for ax in axs[: nc + 2]:
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=13)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_figures(res, outdir: Path, hocbf: bool = False) -> list[Path]:
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    if res.scenario == "inspection":
        title = f"{len(res.agents)}-deputy inspection, explicit ASIF" + (" (HOCBF chief collision)" if hocbf else "")
        paths = [inspection_figure(res, outdir / "inspection.png", title), trajectories_3d(res, outdir / "trajectories_3d.png")]
        if hocbf:
            paths.append(hocbf_figure(res, outdir / "hocbf.png"))
        return paths
    return [generic_figure(res, outdir / f"{res.scenario}.png", f"{res.scenario}, {res.kind}")]


def histogram_figure(stats: dict, path: Path, title: str) -> Path:
    names = stats["names"]
    nc = len(names)
    cols = min(nc, 4)
    rows = -(-nc // cols)
    fig, axs = plt.subplots(rows, cols, figsize=(3.6 * cols, 3 * rows), squeeze=False)
    for k, name in enumerate(names):
        ax = axs.ravel()[k]
        v = stats["min_phi"][:, k]
        ax.hist(v, bins=40, color="C0")
        ax.axvline(0, color="k", ls="--")
        ax.set(title=name, xlabel="min φ over episode", ylabel="episodes")
    for ax in axs.ravel()[nc:]:
        ax.axis("off")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
