"""Figures of the CMR preprocessing (paper Sec. IV-A) and the number behind its claim.

- ``draw_preprocessing_figure``: the paper's "Data preprocessing for 4D radar and LiDAR"
  figure from a ``PreprocessedPair``: (a) the intensity-aligned radar in cylindrical
  projection (geometry as range, and pseudo intensity), (b) the FOV-cropped LiDAR in
  cylindrical projection (geometry and intensity).
- ``draw_intensity_vs_distance``: the "Cumulative distribution heatmaps of intensity versus
  distance": raw radar power, pseudo radar intensity (eq. 8) and LiDAR intensity, each
  normalised per frame as the preprocessing does, histogrammed over distance; every
  distance column is the CDF of the normalised intensity in that distance bin.
- ``intensity_discrepancy``: mean over distance bins of the 1-Wasserstein distance between
  the radar's and the LiDAR's normalised-intensity distributions, for raw and for pseudo
  radar, so the figure's claim is a number. ``space="log"`` (the default) compares
  ``log10`` of the normalised values, in decades: it is scale-free and measures exactly
  what eq. 8 corrects (raw power falls as d^-4, pseudo radar and LiDAR as d^-2).
  ``space="linear"`` compares the normalised values themselves (the area between two CDF
  columns of the heatmaps); with per-frame scaling every signal is squashed towards 0 at
  long range, so that number mostly measures how much mass sits near 0 and can rank raw
  linear power (almost all of it near 0) close to the LiDAR. Both are printed on the figure.
- ``render_frame_figure``: both figures for one pair as two PNGs, ``F.png`` (preprocessing)
  and ``F_intensity.png`` (heatmaps), for ``ltr2 viz frame``.

Functions take a matplotlib ``ax``/``axes`` or a ``fig`` where one is given and return the
figure; the Agg backend is used, nothing opens a window.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import PowerNorm  # noqa: E402
from scipy.stats import wasserstein_distance  # noqa: E402

from ltr2_cmr.preprocess import (  # noqa: E402
    CylindricalProjector,
    PreprocessConfig,
    PreprocessedPair,
    check_transform,
    crop_lidar_fov,
    load_preprocess_config,
    normalize_intensity,
    preprocess_pair,
    pseudo_radar_intensity,
    radar_power_db,
)
from ltr2_core.frames import LidarFrame, RadarFrame  # noqa: E402

RawKind = Literal["linear", "db"]
KINDS = ("raw_radar", "pseudo_radar", "lidar")
TITLES = {"raw_radar": "original radar power", "pseudo_radar": "pseudo radar intensity (eq. 8)",
          "lidar": "LiDAR intensity"}


# -- samples and statistics ------------------------------------------------------------


def _as_list(x):
    return list(x) if isinstance(x, list | tuple) else [x]


def intensity_samples(radar_frames: Sequence[RadarFrame] | RadarFrame, lidar_frames: Sequence[LidarFrame] | LidarFrame,
                      cfg: PreprocessConfig | None = None, T_l_r_priors=None, raw_kind: RawKind = "linear"
                      ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(distance, normalised intensity) samples of the three signals, pooled over frames.

    Each frame is normalised on its own with ``cfg.normalization``, as ``preprocess_pair``
    does. Distances are ranges from each modality's own sensor. Raw radar power is the
    linear received power ``10^(dB/10)`` (eq. 4) with ``raw_kind="linear"`` (same
    normalisation as the pseudo intensity), or the driver's dB mapped by a per-frame
    percentile min-max with ``raw_kind="db"``. ``T_l_r_priors`` (one 4x4 for all frames or
    one per LiDAR frame) crops the LiDAR to the widened radar FOV first; radar points
    beyond ``cfg.max_range_m`` are dropped.
    """
    cfg = cfg or load_preprocess_config()
    radar_frames, lidar_frames = _as_list(radar_frames), _as_list(lidar_frames)
    out: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {k: [] for k in KINDS}
    norm = cfg.normalization
    for rf in radar_frames:
        pts = np.asarray(rf.points, dtype=float).reshape(-1, 3)
        d = np.linalg.norm(pts, axis=1)
        p_db = radar_power_db(rf) if len(pts) else np.zeros(0)
        keep = np.isfinite(d) & np.isfinite(p_db) & (d <= cfg.max_range_m) & (d >= cfg.min_range_m)
        d, p_db = d[keep], p_db[keep]
        if raw_kind == "linear":
            raw = normalize_intensity(10.0 ** (p_db / 10.0), cfg, "radar")
        elif raw_kind == "db":
            raw = np.zeros(p_db.shape, dtype=np.float32)
            if p_db.size:
                lo, hi = np.percentile(p_db, [norm.percentile_low, norm.percentile_high])
                raw = np.clip((p_db - lo) / max(hi - lo, 1e-12), 0.0, 1.0).astype(np.float32)
        else:
            raise ValueError(f"raw_kind must be 'linear' or 'db', got '{raw_kind}'")
        out["raw_radar"].append((d, raw))
        pseudo = pseudo_radar_intensity(p_db, d, cfg.atmospheric_alpha_per_km)
        out["pseudo_radar"].append((d, normalize_intensity(pseudo, cfg, "radar")))
    priors = None
    if T_l_r_priors is not None:
        arr = np.asarray(T_l_r_priors, dtype=float)
        priors = [arr] * len(lidar_frames) if arr.shape == (4, 4) else list(arr)
        if len(priors) != len(lidar_frames):
            raise ValueError(f"{len(priors)} priors for {len(lidar_frames)} LiDAR frames")
    for i, lf in enumerate(lidar_frames):
        if priors is not None:
            lf = crop_lidar_fov(lf, priors[i], cfg)
        pts = np.asarray(lf.points, dtype=float).reshape(-1, 3)
        val = np.asarray(lf.intensity, dtype=float).reshape(-1)
        ok = np.all(np.isfinite(pts), axis=1) & np.isfinite(val)
        out["lidar"].append((np.linalg.norm(pts[ok], axis=1), normalize_intensity(val[ok], cfg, "lidar")))
    return {k: (np.concatenate([d for d, _ in v]) if v else np.zeros(0),
                np.concatenate([x for _, x in v]).astype(float) if v else np.zeros(0)) for k, v in out.items()}


def default_distance_edges(cfg: PreprocessConfig | None = None, step_m: float = 2.0, max_m: float = 50.0
                           ) -> np.ndarray:
    top = min(max_m, (cfg or PreprocessConfig()).max_range_m)
    return np.arange(0.0, top + 1e-9, step_m)


def cdf_heatmap(distance: np.ndarray, values: np.ndarray, distance_edges: np.ndarray,
                intensity_edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(I, D) CDF per distance column (NaN where a column is empty) and the (D,) counts.

    Row i is P(value <= intensity_edges[i + 1]) among the samples of that distance bin.
    """
    hist, _, _ = np.histogram2d(np.clip(values, intensity_edges[0], intensity_edges[-1]), distance,
                                bins=[intensity_edges, distance_edges])
    counts = hist.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        cdf = np.cumsum(hist, axis=0) / counts[None, :]
    cdf[:, counts == 0] = np.nan
    return cdf, counts


@dataclass
class IntensityDiscrepancy:
    """Per-distance-bin W1 between each radar signal and the LiDAR, and their means."""

    raw_vs_lidar: float  #: mean W1 over the bins both have samples in (NaN if none)
    pseudo_vs_lidar: float
    distance_edges: np.ndarray  #: (D + 1,)
    per_bin_raw: np.ndarray  #: (D,) NaN where a bin has too few samples
    per_bin_pseudo: np.ndarray
    radar_counts: np.ndarray  #: (D,)
    lidar_counts: np.ndarray
    raw_kind: str = "linear"
    space: str = "linear"

    @property
    def bins_used(self) -> int:
        return int(np.sum(np.isfinite(self.per_bin_pseudo)))

    @property
    def ratio(self) -> float:
        """pseudo / raw: below 1 means the alignment brings radar closer to LiDAR."""
        return float(self.pseudo_vs_lidar / self.raw_vs_lidar) if self.raw_vs_lidar > 0 else float("nan")

    def summary(self) -> str:
        return (f"W1 to LiDAR over {self.bins_used} distance bins ({self.raw_kind} raw, {self.space} values): "
                f"raw radar {self.raw_vs_lidar:.4f}, pseudo radar {self.pseudo_vs_lidar:.4f} "
                f"(ratio {self.ratio:.2f})")


def _log_values(v: np.ndarray, floor: float) -> np.ndarray:
    return np.log10(np.maximum(v, floor))


def discrepancy_from_samples(samples: dict[str, tuple[np.ndarray, np.ndarray]],
                             distance_edges: np.ndarray | None = None, min_samples: int = 20,
                             space: Literal["linear", "log"] = "linear", log_floor: float = 1e-6,
                             raw_kind: str = "linear") -> IntensityDiscrepancy:
    """``intensity_discrepancy`` on samples from ``intensity_samples``.

    ``space="log"`` compares ``log10(max(value, log_floor))`` (decades) instead of the
    normalised values, a scale-free view of the same distributions.
    """
    edges = default_distance_edges() if distance_edges is None else np.asarray(distance_edges, dtype=float)
    nb = len(edges) - 1
    per = {k: np.full(nb, np.nan) for k in ("raw_radar", "pseudo_radar")}
    rc, lc = np.zeros(nb, dtype=int), np.zeros(nb, dtype=int)
    ld, lv = samples["lidar"]
    if space == "log":
        lv = _log_values(lv, log_floor)
    lbin = np.digitize(ld, edges) - 1
    for kind in per:
        d, v = samples[kind]
        if space == "log":
            v = _log_values(v, log_floor)
        rbin = np.digitize(d, edges) - 1
        for b in range(nb):
            a, c = v[rbin == b], lv[lbin == b]
            rc[b], lc[b] = a.size, c.size
            if a.size >= min_samples and c.size >= min_samples:
                per[kind][b] = wasserstein_distance(a, c)

    def _mean(x):
        return float(np.nanmean(x)) if np.any(np.isfinite(x)) else float("nan")

    return IntensityDiscrepancy(raw_vs_lidar=_mean(per["raw_radar"]), pseudo_vs_lidar=_mean(per["pseudo_radar"]),
                                distance_edges=edges, per_bin_raw=per["raw_radar"], per_bin_pseudo=per["pseudo_radar"],
                                radar_counts=rc, lidar_counts=lc, raw_kind=raw_kind, space=space)


def intensity_discrepancy(radar_frames, lidar_frames, cfg: PreprocessConfig | None = None, T_l_r_priors=None,
                          distance_edges: np.ndarray | None = None, min_samples: int = 20,
                          raw_kind: RawKind = "linear", space: Literal["linear", "log"] = "log"
                          ) -> IntensityDiscrepancy:
    """Mean (over distance bins) W1 of raw radar vs LiDAR and of pseudo radar vs LiDAR.

    A bin counts when both the radar and the LiDAR have ``min_samples`` samples in it.
    ``space="log"``: W1 between ``log10(max(v, 1e-6))`` distributions, in decades (see the
    module doc for why this is the default); ``space="linear"``: W1 of the normalised values
    on [0, 1], the area between two CDF columns of ``draw_intensity_vs_distance``'s heatmaps.
    """
    cfg = cfg or load_preprocess_config()
    edges = default_distance_edges(cfg) if distance_edges is None else distance_edges
    s = intensity_samples(radar_frames, lidar_frames, cfg, T_l_r_priors, raw_kind)
    return discrepancy_from_samples(s, edges, min_samples, space=space, raw_kind=raw_kind)


# -- drawing ---------------------------------------------------------------------------


def draw_cdf_heatmap(ax, distance: np.ndarray, values: np.ndarray, distance_edges: np.ndarray,
                     intensity_edges: np.ndarray, title: str = "", cmap: str = "viridis",
                     ylabel: str = "normalised intensity"):
    """One CDF heatmap (x: distance, y: normalised intensity, colour: CDF) into ``ax``."""
    cdf, counts = cdf_heatmap(distance, values, distance_edges, intensity_edges)
    im = ax.pcolormesh(distance_edges, intensity_edges, np.ma.masked_invalid(cdf), cmap=cmap, vmin=0.0, vmax=1.0,
                       shading="flat")
    ax.set_xlabel("distance [m]")
    ax.set_ylabel(ylabel)
    ax.set_title(f"{title} (n={int(counts.sum())})", fontsize=9)
    return im


def draw_intensity_vs_distance(radar_frames, lidar_frames, cfg: PreprocessConfig | None = None,
                               T_l_r_priors=None, axes=None, distance_edges: np.ndarray | None = None,
                               intensity_bins: int = 40, raw_kind: RawKind = "linear", min_samples: int = 20,
                               space: Literal["linear", "log"] = "linear", log_floor: float = 1e-6):
    """The three CDF heatmaps (raw radar, pseudo radar, LiDAR) and the W1 numbers in the title.

    ``axes``: three matplotlib axes, or None for a new 1 x 3 figure. ``space="log"`` puts
    ``log10`` of the normalised intensity (from ``log_floor`` to 1) on the y axis instead of
    the paper's linear [0, 1]. Returns the figure.
    """
    cfg = cfg or load_preprocess_config()
    edges = default_distance_edges(cfg) if distance_edges is None else np.asarray(distance_edges, dtype=float)
    samples = intensity_samples(radar_frames, lidar_frames, cfg, T_l_r_priors, raw_kind)
    d_lin = discrepancy_from_samples(samples, edges, min_samples, space="linear", raw_kind=raw_kind)
    d_log = discrepancy_from_samples(samples, edges, min_samples, space="log", raw_kind=raw_kind)
    if axes is None:
        fig, axes = plt.subplots(1, 3, figsize=(15, 4.2), sharey=True, constrained_layout=True)
    else:
        fig = axes[0].figure
    if space == "log":
        iedges = np.linspace(np.log10(log_floor), 0.0, intensity_bins + 1)
        ylabel = "log10 normalised intensity"
    else:
        iedges = np.linspace(0.0, 1.0, intensity_bins + 1)
        ylabel = "normalised intensity"
    im = None
    for ax, kind in zip(axes, KINDS, strict=True):
        title = TITLES[kind] + (" [dB]" if kind == "raw_radar" and raw_kind == "db" else "")
        d, v = samples[kind]
        if space == "log":
            v = _log_values(v, log_floor)
        im = draw_cdf_heatmap(ax, d, v, edges, iedges, title=title, ylabel=ylabel if ax is axes[0] else "")
    fig.colorbar(im, ax=list(axes), label="cumulative distribution", shrink=0.9)
    fig.suptitle("Cumulative distribution of intensity vs distance. Mean W1 to LiDAR over "
                 f"{d_log.bins_used} distance bins, raw / pseudo radar: log10 values {d_log.raw_vs_lidar:.3f} / "
                 f"{d_log.pseudo_vs_lidar:.3f} decades, normalised values {d_lin.raw_vs_lidar:.3f} / "
                 f"{d_lin.pseudo_vs_lidar:.3f}", fontsize=10)
    return fig


def _show_image(ax, img: np.ndarray, mask: np.ndarray, cmap: str, label: str, vmin=None, vmax=None,
                sparse: bool = False, fig=None, gamma: float | None = None):
    H, W = mask.shape
    norm = None
    if gamma is not None:  # intensities crowd near 0 (d^-2 fall-off): a gamma < 1 colour scale shows them
        norm, vmin, vmax = PowerNorm(gamma, vmin=vmin, vmax=vmax), None, None
    if sparse:  # a few hundred radar pixels vanish in a 675-wide image: draw them as markers
        ax.imshow(np.zeros((H, W)), cmap="gray", vmin=0.0, vmax=1.0, aspect="auto", interpolation="nearest")
        rows, cols = np.nonzero(mask)
        im = ax.scatter(cols, rows, c=img[rows, cols], s=9, marker="s", cmap=cmap, vmin=vmin, vmax=vmax,
                        norm=norm, linewidths=0)
        ax.set_xlim(-0.5, W - 0.5)
        ax.set_ylim(H - 0.5, -0.5)
    else:
        im = ax.imshow(np.ma.masked_where(~mask, img), cmap=cmap, vmin=vmin, vmax=vmax, norm=norm, aspect="auto",
                       interpolation="nearest")
        ax.set_facecolor("black")
    (fig or ax.figure).colorbar(im, ax=ax, label=label, pad=0.01, fraction=0.03)
    ticks = np.linspace(0, W, 9)
    ax.set_xticks(ticks - 0.5)
    ax.set_xticklabels([f"{180 - 360 * t / W:.0f}" for t in ticks], fontsize=7)
    ax.set_ylabel("row (ring)", fontsize=8)


def draw_preprocessing_figure(pair: PreprocessedPair, fig=None, max_range_m: float | None = None,
                              title: str | None = None):
    """The paper's preprocessing figure: (a) radar geometry + intensity, (b) LiDAR geometry + intensity.

    Geometry is shown as the range of the pixel's (x, y, z); x ticks are azimuth in
    degrees (180 at the left edge, 0 = forward in the middle, growing clockwise). Returns
    the figure (a new 14 x 9 inch one unless ``fig`` is given).
    """
    fig = fig or plt.figure(figsize=(14, 9), constrained_layout=True)
    axes = fig.subplots(4, 1, sharex=True)
    r_range = np.linalg.norm(pair.radar_geometry, axis=2)
    l_range = np.linalg.norm(pair.lidar_geometry, axis=2)
    vmax = max_range_m or float(max(np.max(l_range, initial=1.0), np.max(r_range, initial=1.0)))
    _show_image(axes[0], r_range, pair.radar_mask, "turbo", "range [m]", 0.0, vmax, sparse=True, fig=fig)
    axes[0].set_title(f"(a) intensity-aligned radar, cylindrical projection: geometry "
                      f"({int(pair.radar_mask.sum())} px)", fontsize=9, loc="left")
    _show_image(axes[1], pair.radar_intensity, pair.radar_mask, "inferno", "pseudo intensity (gamma 0.5)", 0.0, 1.0,
                sparse=True, fig=fig, gamma=0.5)
    axes[1].set_title("(a) intensity-aligned radar: normalised pseudo intensity", fontsize=9, loc="left")
    _show_image(axes[2], l_range, pair.lidar_mask, "turbo", "range [m]", 0.0, vmax, fig=fig)
    axes[2].set_title(f"(b) FOV-cropped LiDAR, cylindrical projection: geometry ({int(pair.lidar_mask.sum())} px)",
                      fontsize=9, loc="left")
    _show_image(axes[3], pair.lidar_intensity, pair.lidar_mask, "inferno", "intensity (gamma 0.5)", 0.0, 1.0, fig=fig,
                gamma=0.5)
    axes[3].set_title("(b) FOV-cropped LiDAR: normalised intensity", fontsize=9, loc="left")
    axes[3].set_xlabel("azimuth [deg] (LiDAR frame, 0 = forward, left of the image = left of the robot)")
    fig.suptitle(title or f"Data preprocessing: LiDAR t={pair.lidar_stamp:.3f} s, radar t={pair.radar_stamp:.3f} s, "
                 f"image {pair.shape[0]}x{pair.shape[1]}", fontsize=10)
    return fig


def render_frame_figure(lidar: LidarFrame, radar: RadarFrame, T_l_r_prior: np.ndarray, out_png: str | Path,
                        cfg: PreprocessConfig | None = None, projector: CylindricalProjector | None = None,
                        dpi: int = 110) -> list[Path]:
    """Write ``out_png`` (preprocessing figure) and ``<stem>_intensity.png`` (heatmaps of this pair).

    ``F_intensity.png`` has the heatmaps twice: normalised intensity on a linear axis (the
    paper's look, top) and on a log10 axis (bottom); they use the FOV-cropped LiDAR of this
    pair and bins with at least 5 samples. Returns the two paths written.
    """
    cfg = cfg or load_preprocess_config()
    T = check_transform(T_l_r_prior)
    projector = projector or CylindricalProjector.from_config(cfg)
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    pair = preprocess_pair(lidar, radar, T, cfg, projector)
    fig = draw_preprocessing_figure(pair)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    out_int = out.with_name(out.stem + "_intensity" + (out.suffix or ".png"))
    fig, axes = plt.subplots(2, 3, figsize=(15, 8), sharex=True, constrained_layout=True)
    for row, space in zip(axes, ("linear", "log"), strict=True):
        draw_intensity_vs_distance([radar], [lidar], cfg, T_l_r_priors=T, axes=row, min_samples=5, space=space)
    fig.savefig(out_int, dpi=dpi)
    plt.close(fig)
    return [out, out_int]
