"""The figure of `mbq models inspect`: relative error against bit width, per module group.

Takes `mbq.model.inspect.Inspection` objects (one or more models, drawn side by side for comparison)
and returns the matplotlib Figure; never reads the registry.
"""

from __future__ import annotations

from typing import Sequence

from matplotlib.figure import Figure

from mbq.report import palette

_SERIES = (
    ("encoder_latent", "encoder quantized: visual latents"),
    ("encoder_rollout", "encoder quantized: k-step prediction"),
    ("predictor_1step", "predictor quantized: 1-step prediction"),
    ("predictor_kstep", "predictor quantized: k-step prediction"),
)


def inspect_figure(results: Sequence, labels: Sequence[str] | None = None, axes=None) -> Figure:
    """One panel per inspected model: relative latent error (log scale) against RTN bit width.

    results: Inspection objects; labels: panel titles (default: model name and weight hash).
    """
    if not results:
        raise ValueError("inspect figure: nothing to draw")
    with palette.report_style():
        if axes is None:
            fig, axs = palette.subplots(1, len(results), figsize=(3.5 * len(results), 3.0), squeeze=False, sharey=True)
            axs = list(axs[0])
        else:
            axs = list(axes) if hasattr(axes, "__len__") else [axes]
            fig = axs[0].figure
        for i, (ax, r) in enumerate(zip(axs, results)):
            for j, (key, label) in enumerate(_SERIES):
                vals = getattr(r, key)
                bits = [b for b in r.bits if vals.get(b, 0) > 0]
                ax.plot(bits, [vals[b] for b in bits], marker="o", ms=3, lw=1.2, color=palette.series_color(j),
                        ls="-" if key.startswith("predictor") else "--", label=label.replace("k-step", f"{r.k}-step"))
            ax.set_yscale("log")
            ax.set_xticks(list(r.bits))
            ax.invert_xaxis()
            ax.set_xlabel("RTN bits")
            title = labels[i] if labels else f"{r.name} {r.weight_hash[:12]}"
            ax.set_title(f"{title}\nblocks' share {r.block_share.share:.2f}", fontsize=8)
        axs[0].set_ylabel("relative error")
        axs[0].legend(fontsize=6, loc="upper left")
        fig.tight_layout()
    return fig


__all__ = ["inspect_figure"]
