"""`--report DIR`: per view, observed | fitted | residual, and the cost against the step."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from invlight import render


def write_report(folder, scene, images, result) -> None:
    # matplotlib's pyplot-free API: no backend is chosen for the process.
    from matplotlib.figure import Figure

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    fitted = render(result.scene, mode=result.stats.mode, dtype=np.float64)
    for i, (obs, fit) in enumerate(zip(images, fitted)):
        residual = (fit - obs).mean(axis=2)
        scale = max(float(np.abs(residual).max()), 1e-12)
        fig = Figure(figsize=(12, 4.2))
        axes = fig.subplots(1, 3)
        for ax, img, title in zip(axes[:2], (obs, fit), ("observed", "fitted")):
            ax.imshow(np.clip(img, 0, 1) ** (1 / 2.2))
            ax.set_title(title)
        im = axes[2].imshow(residual, cmap="RdBu_r", vmin=-scale, vmax=scale)
        axes[2].set_title("fitted - observed (mean of RGB)")
        fig.colorbar(im, ax=axes[2], fraction=0.046)
        for ax in axes:
            ax.set_axis_off()
        fig.tight_layout()
        fig.savefig(folder / f"view_{i:03d}.png", dpi=80)
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    ax.semilogy(np.maximum(result.history, 1e-300))
    ax.set_xlabel("step")
    ax.set_ylabel("cost (half the sum of squared residuals)")
    ax.set_title(f"{result.stats.solver}, {result.stats.dtype}: {result.stats.status.name}")
    fig.tight_layout()
    fig.savefig(folder / "cost.png", dpi=80)
