"""The Monte Carlo section's figures, drawn from the flights it recorded: no flight, no solver.

The section records what its figures draw while it evaluates (`Recorded`, written to
`flights.npz` beside summary.csv); `draw` reads that file alone and writes into `figures/`:
flights_<strategy>.png (the first `figure_samples` flights through the study's first wind class,
red where collided, with the adversarial worst), min_clearance.png (per wind class, every
strategy's distribution of the per-sample min path clearance) and, with a funnel,
containment_ratio.png (c_k eta_k^T Q_k^-1 eta_k along flights that start on the boundary of
E_0, with the adversarial worst). `draw(folder)` redraws them from a study's result folder.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jaxscp.config import Scenario

FILE = "flights.npz"
HISTOGRAM_BINS = 50


@dataclass(frozen=True, kw_only=True)
class Flights:
    """One strategy's recorded figure flights."""

    paths: np.ndarray  # (n, 1 + N S, 3) positions at the start and every sub-step end
    collided: np.ndarray  # (n,) bool
    nominal: np.ndarray  # (N + 1, 6) the nodes the strategy tracks
    worst: np.ndarray | None = None  # (1 + N S, 3) the adversarial worst flight's positions


@dataclass(frozen=True, kw_only=True)
class Recorded:
    """What the section's figures draw, recorded when it was flown."""

    wind_class: str  # of the flights (the study's first class)
    w_max: float  # the study's wind bound
    flights: dict[str, Flights]  # per strategy
    histograms: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]  # class -> name -> (counts,
    # bin edges) of the per-sample min path clearance
    ratios: dict[str, np.ndarray]  # class -> (n, N + 1) containment ratios at the nodes
    ratio_worst: np.ndarray | None = None  # (N + 1,) of the adversarial worst


def histogram(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(counts, edges) of per-sample values in `HISTOGRAM_BINS` equal bins over their range."""
    return np.histogram(np.asarray(values), bins=HISTOGRAM_BINS)


def save(recorded: Recorded, path: Path) -> None:
    """Write `recorded` as an npz file (plain arrays, no pickles)."""
    arrays: dict[str, np.ndarray] = {
        "wind_class": np.array(recorded.wind_class),
        "w_max": np.array(recorded.w_max),
    }
    for name, f in recorded.flights.items():
        arrays |= {
            f"flights/{name}/paths": f.paths,
            f"flights/{name}/collided": f.collided,
            f"flights/{name}/nominal": f.nominal,
        }
        if f.worst is not None:
            arrays[f"flights/{name}/worst"] = f.worst
    for wind_class, hists in recorded.histograms.items():
        for name, (counts, edges) in hists.items():
            arrays[f"histograms/{wind_class}/{name}/counts"] = counts
            arrays[f"histograms/{wind_class}/{name}/edges"] = edges
    arrays |= {f"ratios/{wind_class}": r for wind_class, r in recorded.ratios.items()}
    if recorded.ratio_worst is not None:
        arrays["ratio_worst"] = recorded.ratio_worst
    np.savez_compressed(path, **arrays)


def load(path: Path) -> Recorded:
    """The `Recorded` that `save` wrote to `path`."""
    with np.load(path, allow_pickle=False) as data:
        arrays = {key: data[key] for key in data.files}  # in the order written
    flights: dict[str, dict[str, np.ndarray]] = {}
    histograms: dict[str, dict[str, dict[str, np.ndarray]]] = {}
    ratios = {}
    for key, a in arrays.items():
        kind, *rest = key.split("/")
        if kind == "flights":
            flights.setdefault(rest[0], {})[rest[1]] = a
        elif kind == "histograms":
            histograms.setdefault(rest[0], {}).setdefault(rest[1], {})[rest[2]] = a
        elif kind == "ratios":
            ratios[rest[0]] = a
    return Recorded(
        wind_class=str(arrays["wind_class"]),
        w_max=float(arrays["w_max"]),
        flights={name: Flights(**f) for name, f in flights.items()},
        histograms={
            wc: {name: (h["counts"], h["edges"]) for name, h in hists.items()}
            for wc, hists in histograms.items()
        },
        ratios=ratios,
        ratio_worst=arrays.get("ratio_worst"),
    )


def draw(folder: Path, scenario: Scenario | None = None) -> list[Path]:
    """Draw the figures of a result folder from its `flights.npz` into `folder/figures`, and
    return their paths. `scenario`: the study's; by default the one its manifest.json records."""
    folder = Path(folder)
    if scenario is None:
        from jaxscp.study import study_from_mapping

        manifest = json.loads((folder / "manifest.json").read_text())
        scenario = study_from_mapping(manifest["configuration"]).scenario
    return draw_recorded(load(folder / FILE), scenario, folder / "figures")


def draw_recorded(recorded: Recorded, scenario: Scenario, folder: Path) -> list[Path]:
    """flights_<strategy>.png, min_clearance.png and, with containment ratios,
    containment_ratio.png of `recorded` into `folder`; returns their paths."""
    from jaxscp import plotting

    folder.mkdir(parents=True, exist_ok=True)
    written = [
        _flights_figure(plotting, scenario, recorded, name, f, folder)
        for name, f in recorded.flights.items()
    ]
    written.append(_min_clearance_figure(plotting.plt, recorded, folder))
    if recorded.ratios:
        written.append(_containment_figure(plotting.plt, recorded, folder))
    return written


def _flights_figure(plotting, scenario, recorded, name, flights, folder) -> Path:
    """flights_<name>.png: the flights over the obstacles, red where collided."""
    plt = plotting.plt
    fig, ax = plt.subplots(figsize=(9, 4.5))
    plotting.draw_obstacles(ax, scenario, "xy")
    for p, hit in zip(flights.paths, flights.collided):
        ax.plot(p[:, 0], p[:, 1], lw=0.7, color="tab:red" if hit else "tab:blue", alpha=0.6)
    nom = flights.nominal
    ax.plot(nom[:, 0], nom[:, 1], "k--", lw=1.0, label="nominal nodes")
    if flights.worst is not None:
        w = flights.worst
        ax.plot(w[:, 0], w[:, 1], color="k", lw=1.6, label="adversarial worst")
    ax.set_xlim(*plotting.scene_limits(scenario, 0))
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(
        f"{name}: {len(flights.paths)} flights, wind {recorded.wind_class}, "
        f"|w| <= {recorded.w_max} ({scenario.wind_channel}), red = collided"
    )
    fig.tight_layout()
    path = folder / f"flights_{name}.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _min_clearance_figure(plt, recorded, folder) -> Path:
    """min_clearance.png: per wind class, each strategy's empirical distribution of the min
    path clearance, the share of samples at or below each clearance (from the recorded
    histograms: exact at the bin edges). At 0 it reads the collision rate; a strategy whose
    samples agree (WARC in constant wind) is a step, not a spike that hides the others."""
    classes = list(recorded.histograms)
    cols = min(4, len(classes))
    rows = -(-len(classes) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.0 * rows), squeeze=False)
    spare = list(axes.flat[len(classes) :])
    for ax in spare:
        ax.axis("off")
    for ax, wc in zip(axes.flat, classes):
        for name, (counts, edges) in recorded.histograms[wc].items():
            share = np.concatenate([[0.0], np.cumsum(counts) / max(int(np.sum(counts)), 1)])
            ax.plot(edges, share, lw=1.0, label=name)
        ax.axvline(0.0, color="k", lw=0.8)
        ax.set_ylim(0.0, 1.02)
        ax.set_title(wc, fontsize=9)
        ax.set_xlabel("min path clearance [m]")
        ax.set_ylabel("share of samples <= clearance", fontsize=8)
    if spare:  # the legend in the first empty panel, clear of the curves
        spare[0].legend(*axes[0][0].get_legend_handles_labels(), loc="center", fontsize=8)
    else:
        axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    path = folder / "min_clearance.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _containment_figure(plt, recorded, folder) -> Path:
    """containment_ratio.png: the ratio at every node, per flight."""
    fig, ax = plt.subplots(figsize=(8, 4))
    for r in recorded.ratios.values():
        ax.plot(np.arange(r.shape[1]), r.T, lw=0.5, alpha=0.5)
    if recorded.ratio_worst is not None:
        w = recorded.ratio_worst
        ax.plot(np.arange(len(w)), w, "k", lw=1.8, label="adversarial worst")
        ax.legend(fontsize=8)
    ax.axhline(1.0, color="tab:red", lw=1.2)
    ax.set_xlabel("node k")
    ax.set_ylabel(r"$c_k\,\eta_k^T Q_k^{-1} \eta_k$")
    ax.set_title("Funnel containment ratio per node (starts on the boundary of E_0)")
    fig.tight_layout()
    path = folder / "containment_ratio.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
