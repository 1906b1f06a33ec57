"""The benchmark's plot: throughput against volume size, per net, for every method."""

from __future__ import annotations


def plot_results(results: dict, path: str) -> None:
    """Throughput (best, Mvoxel/s) against volume size for every method, one panel per net.

    Order 1 float32 (the figure every method shares) in colour; the OpenCL end-to-end
    figures of the other orders and dtypes as thin grey lines; the copy floors dotted.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = results["rows"]
    nets = sorted({r["net"] for r in rows}) or ["(none)"]
    fig, axes = plt.subplots(1, len(nets), figsize=(6.5 * len(nets) + 3, 5.2), squeeze=False)
    colours = plt.get_cmap("tab10").colors
    for ax, net in zip(axes[0], nets, strict=True):
        headline, other = {}, {}
        for r in rows:
            if r["net"] != net:
                continue
            key = r["method"]
            if r.get("order") == 1 and r.get("dtype") == "float32":
                headline.setdefault(key, []).append((r["size"], r["best_mvox_s"]))
            elif r["method"].startswith("opencl") and r["clock"] == "e2e":
                other.setdefault(f"{key} o{r['order']} {r['dtype']}", []).append(
                    (r["size"], r["best_mvox_s"])
                )
        for i, (_label, pts) in enumerate(sorted(other.items())):
            pts.sort()
            ax.plot(
                *zip(*pts, strict=True),
                color="0.6",
                lw=0.8,
                ls="--",
                marker=".",
                label="OpenCL end to end, other orders/dtypes" if i == 0 else None,
            )
        for i, (label, pts) in enumerate(sorted(headline.items())):
            pts.sort()
            ax.plot(
                *zip(*pts, strict=True),
                color=colours[i % len(colours)],
                lw=2,
                marker="o",
                label=label,
            )
        floors = sorted(results.get("floors", []), key=lambda f: f["size"])
        if floors:
            xs = [f["size"] for f in floors]
            ax.plot(
                xs,
                [f["copy_kernel"]["best_mvox_s"] for f in floors],
                "k:",
                marker="s",
                label="OpenCL copy kernel (floor)",
            )
            ax.plot(
                xs,
                [f["numpy_memcpy"]["best_mvox_s"] for f in floors],
                color="0.4",
                ls=":",
                marker="^",
                label="numpy memcpy",
            )
        ax.set_yscale("log")
        ax.set_xlabel("volume edge N (N³ voxels)")
        ax.set_ylabel("Mvoxel/s of output (best)")
        ax.set_title(f"{net}: order 1, float32 input")
        ax.grid(True, which="both", alpha=0.3)
    handles, labels = axes[0][-1].get_legend_handles_labels()
    fig.legend(handles, labels, loc="center right", fontsize=7)
    fig.suptitle("birffd_cl warp throughput against the iterative baselines")
    fig.tight_layout(rect=(0, 0, 1 - 2.8 / fig.get_figwidth(), 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
