"""Figures for training and evaluation reports, as PNG bytes (matplotlib's Agg backend, no display).

* :func:`loss_curves_png`: metric curves over steps (training losses, learning rate, validation);
  :func:`compare_curves_png` the same with one labelled line per setting (benchmarks' learning curves).
* :func:`error_cdf_png`: cumulative distributions of translation and rotation errors per method.
* :func:`histograms_png`: one histogram per quantity (e.g. the quality of the map stage's heads).
* :func:`trajectory_png`: top-down view (world x-z plane; OpenCV's y axis points down, so for upright
  scans it is the height) of estimated vs true camera centres, one panel per scan.
"""

from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)
import numpy as np  # noqa: E402


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def loss_curves_png(series: dict[str, list[tuple[int, float]]], title: str) -> bytes:
    """One panel per metric: ``series[name] = [(step, value), ...]``."""
    if not series:
        raise ValueError("loss_curves_png: no series to plot")
    return compare_curves_png({name: {"": series[name]} for name in sorted(series)}, title)


def compare_curves_png(panels: dict[str, dict[str, list[tuple[float, float]]]], title: str,
                       references: dict[str, float] | None = None, xlabel: str = "step") -> bytes:
    """One panel per quantity, one labelled line per setting: ``panels[quantity][setting] = [(step,
    value), ...]``, panels in that order; ``references[quantity]`` draws a dashed horizontal line (a target,
    the constant pose)."""
    names = list(panels)
    if not names:
        raise ValueError("compare_curves_png: no panels to plot")
    cols = min(3, len(names))
    rows = -(-len(names) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.0 * rows), squeeze=False, layout="constrained")
    for ax, name in zip(axes.flat, names):
        for label, points in panels[name].items():
            points = sorted(points)
            ax.plot([p[0] for p in points], [p[1] for p in points], lw=1.2, label=label or None)
        if references and name in references:
            ax.axhline(references[name], color="0.4", ls="--", lw=0.8)
        if any(panels[name]):
            ax.legend(fontsize=7)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel(xlabel, fontsize=8)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    fig.suptitle(title)
    return _png(fig)


def error_cdf_png(errors: dict[str, tuple[np.ndarray, np.ndarray]], title: str) -> bytes:
    """``errors[method] = (t_err_m, r_err_deg)``: CDFs of translation (cm, log axis) and rotation (deg)."""
    if not errors:
        raise ValueError("error_cdf_png: no errors to plot")
    fig, (ax_t, ax_r) = plt.subplots(1, 2, figsize=(9, 3.4))
    for method, (t_err_m, r_err_deg) in errors.items():
        for ax, values in ((ax_t, np.asarray(t_err_m) * 100.0), (ax_r, np.asarray(r_err_deg))):
            finite = np.sort(values[np.isfinite(values)])
            if finite.size:
                ax.step(finite, np.arange(1, finite.size + 1) / values.size * 100.0, where="post", label=method)
    ax_t.set_xscale("log")
    ax_t.set_xlabel("translation error (cm)")
    ax_r.set_xlabel("rotation error (deg)")
    for ax in (ax_t, ax_r):
        ax.set_ylabel("% of frames")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title)
    return _png(fig)


def trajectory_png(tracks: dict[str, tuple[np.ndarray, np.ndarray]], title: str, max_panels: int = 6) -> bytes:
    """``tracks[scan] = (est_centres_n3, true_centres_n3)`` in one world frame: top-down (x, z) view."""
    names = sorted(tracks)[:max_panels]
    if not names:
        raise ValueError("trajectory_png: no tracks to plot")
    cols = min(3, len(names))
    rows = -(-len(names) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.0 * cols, 4.0 * rows), squeeze=False)
    for ax, name in zip(axes.flat, names):
        est, gt = (np.asarray(a, np.float64).reshape(-1, 3) for a in tracks[name])
        ax.plot(gt[:, 0], gt[:, 2], "-o", ms=2, lw=1, color="tab:green", label="true")
        ax.plot(est[:, 0], est[:, 2], "o", ms=2, color="tab:red", label="estimated")
        for a, b in zip(est, gt):
            ax.plot([a[0], b[0]], [a[2], b[2]], color="0.6", lw=0.5)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    fig.suptitle(title)
    return _png(fig)


def histograms_png(values: dict[str, np.ndarray], title: str, bins: int = 20) -> bytes:
    """One histogram panel per quantity: ``values[name] = 1-D array`` (non-finite values left out)."""
    names = [n for n in values if np.isfinite(np.asarray(values[n], np.float64)).any()]
    if not names:
        raise ValueError("histograms_png: no finite values to plot")
    fig, axes = plt.subplots(1, len(names), figsize=(4.0 * len(names), 3.0), squeeze=False)
    for ax, name in zip(axes.flat, names):
        data = np.asarray(values[name], np.float64)
        ax.hist(data[np.isfinite(data)], bins=bins, color="tab:blue", alpha=0.8)
        ax.set_title(f"{name} (n={int(np.isfinite(data).sum())})", fontsize=9)
        ax.set_ylabel("units", fontsize=8)
        ax.grid(alpha=0.3)
    fig.suptitle(title, y=1.06)  # above the panel titles
    return _png(fig)
