"""CMR preprocessing (paper Sec. IV-A): FOV crop, pseudo radar intensity, normalisation,
cylindrical projection, the assembled pair, and the intensity-alignment claim on simulator
frames."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from ltr2_cmr.preprocess import (
    CylindricalProjector,
    NormalizationConfig,
    PreprocessConfig,
    collate_pairs,
    crop_lidar_fov,
    default_config_dir,
    load_preprocess_config,
    normalize_intensity,
    preprocess_pair,
    pseudo_radar_intensity,
    radar_power_db,
)
from ltr2_core.frames import LidarFrame, RadarFrame

# Ring elevations of the Helios in ring order (ring 0 = -55°, ring 22 = 0°, ring 31 = +15°).
HELIOS_ELEV = yaml.safe_load((default_config_dir() / "sensors" / "helios32.yaml").read_text())["ring_elevations_deg"]


def _yaw(deg: float, xyz=(0.0, 0.0, 0.0)) -> np.ndarray:
    c, s = np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg))
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = xyz
    return T


def _dirs(az_rad, el_rad, r):
    az, el, r = np.broadcast_arrays(np.asarray(az_rad, float), np.asarray(el_rad, float), np.asarray(r, float))
    return np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], axis=-1)


@pytest.fixture(scope="module")
def cfg() -> PreprocessConfig:
    return load_preprocess_config()


@pytest.fixture(scope="module")
def proj(cfg) -> CylindricalProjector:
    return CylindricalProjector.from_config(cfg)


# -- config ----------------------------------------------------------------------------


def test_config_defaults_match_paper(cfg, proj):
    assert cfg.theta_mask_deg == 135.0
    assert cfg.atmospheric_alpha_per_km == 0.03
    assert (cfg.image_rows, cfg.image_cols) == (32, 675)
    assert cfg.rows_by_ring
    assert cfg.elevation_mask_deg[0] < -22.5 and cfg.elevation_mask_deg[1] > 22.5  # wider than the radar's 45°
    assert PreprocessConfig() == cfg  # the yaml and the schema defaults agree
    assert proj.shape == (32, 675)
    np.testing.assert_allclose(np.rad2deg(proj.row_elevation), sorted(HELIOS_ELEV, reverse=True), atol=1e-9)


def test_config_overrides_and_errors(tmp_path):
    assert load_preprocess_config(default_config_dir()) == load_preprocess_config()  # a directory works too
    (tmp_path / "ltr2.yaml").write_text("doppler: {}\n")
    assert load_preprocess_config(tmp_path) == PreprocessConfig()  # no section: the paper's defaults
    c = load_preprocess_config(overrides={"theta_mask_deg": 150.0, "normalization.method": "fixed",
                                          "preprocess.max_range_m": 60.0})
    assert (c.theta_mask_deg, c.normalization.method, c.max_range_m) == (150.0, "fixed", 60.0)
    with pytest.raises(KeyError):
        load_preprocess_config(overrides={"no_such_key": 1})
    bad = tmp_path / "ltr2.yaml"
    bad.write_text(yaml.safe_dump({"preprocess": {"theta_mask": 1.0}}))
    with pytest.raises(ValueError):  # pydantic ValidationError is a ValueError; extra keys forbidden
        load_preprocess_config(bad)
    with pytest.raises(FileNotFoundError):
        load_preprocess_config(tmp_path / "missing.yaml")


# -- cylindrical projection ------------------------------------------------------------


def test_projection_known_pixels_and_back(proj):
    W = proj.cols
    dtheta = 2 * np.pi / W
    # Forward is the centre of column 337; column 0 starts behind the sensor; u grows clockwise.
    assert proj.column_of(np.array([0.0]))[0] == 337
    assert proj.column_of(np.array([np.pi - 1e-9]))[0] == 0
    assert proj.column_of(np.array([-np.pi + 1e-9]))[0] == W - 1
    assert proj.column_of(np.array([np.pi / 2]))[0] < 337 < proj.column_of(np.array([-np.pi / 2]))[0]  # left < right

    cols = np.array([0, 100, 337, 400, 674])
    rings = np.array([0, 5, 22, 31, 12])  # ring 22 is 0°, ring 31 the top (+15°), ring 0 the bottom (-55°)
    az = np.pi - (cols + 0.5) * dtheta
    el = np.deg2rad(np.asarray(HELIOS_ELEV)[rings])
    pts = _dirs(az, el, np.array([5.0, 12.0, 30.0, 7.5, 2.0]))
    expected_rows = 31 - rings  # row 0 = highest ring
    # Rows by nearest ring elevation (no ring index) and by ring index agree at ring elevations.
    for ring in (None, rings):
        g, inten, mask, pix = proj.project(pts, np.arange(5.0), ring=ring)
        np.testing.assert_array_equal(pix, np.stack([expected_rows, cols], axis=1))
        assert mask.sum() == 5 and mask[expected_rows, cols].all()
        np.testing.assert_allclose(g[expected_rows, cols], pts, atol=1e-5)
        np.testing.assert_allclose(inten[expected_rows, cols], np.arange(5.0))
        back = proj.unproject(pix[:, 0], pix[:, 1], np.linalg.norm(pts, axis=1))
        np.testing.assert_allclose(back, pts, atol=1e-9)
    assert pix[1, 0] == 26 and HELIOS_ELEV[5] == -32.0  # ring 5 (-32°) sits in row 26
    assert HELIOS_ELEV[22] == 0.0 and HELIOS_ELEV[31] == 15.0 and HELIOS_ELEV[0] == -55.0


def test_unproject_within_pixel_resolution(proj):
    rng = np.random.default_rng(3)
    n = 2000
    az = rng.uniform(-np.pi, np.pi, n)
    el = np.deg2rad(rng.uniform(-55.0, 15.0, n))
    r = rng.uniform(1.0, 60.0, n)
    pts = _dirs(az, el, r)
    pix = proj.pixels_of(pts)
    assert (pix >= 0).all()
    back = proj.unproject(pix[:, 0], pix[:, 1], r)
    az_b = np.arctan2(back[:, 1], back[:, 0])
    el_b = np.arcsin(back[:, 2] / r)
    daz = np.abs(np.angle(np.exp(1j * (az_b - az))))
    assert daz.max() <= proj.dtheta / 2 + 1e-9
    # elevation: within half the spacing to the neighbouring ring (non-uniform beams)
    elev = proj.row_elevation
    gaps = np.abs(np.diff(elev))
    half_gap = np.maximum(np.r_[gaps, gaps[-1]], np.r_[gaps[0], gaps]) / 2
    assert np.all(np.abs(el_b - el) <= half_gap[pix[:, 0]] + 1e-9)
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), r)


def test_nearest_point_per_pixel_wins(proj):
    az, el = 0.01, np.deg2rad(4.0)
    pts = _dirs([az, az, az], [el, el, el], [20.0, 3.0, 9.0])
    g, inten, mask, pix = proj.project(pts, np.array([1.0, 2.0, 3.0]))
    assert (pix == pix[0]).all() and mask.sum() == 1
    r, c = pix[0]
    np.testing.assert_allclose(g[r, c], pts[1], atol=1e-6)
    assert inten[r, c] == 2.0
    index, _ = proj.index_image(pts)
    assert index[r, c] == 1
    # ties keep the lowest index; order of the input does not matter
    g2, i2, _, _ = proj.project(pts[::-1], np.array([3.0, 2.0, 1.0]))
    assert i2[r, c] == 2.0


def test_rows_by_ring_and_out_of_band(proj):
    # A point with a ring index goes to that ring's row even if its elevation is between rings.
    p = _dirs([0.3], [np.deg2rad(-35.0)], [4.0])
    assert proj.pixels_of(p, ring=np.array([2]))[0, 0] == 31 - 2
    assert proj.pixels_of(p)[0, 0] == 31 - 4  # nearest ring elevation: -36°
    # Far above the top ring (+15° + margin) or below -55° - margin: not projected.
    p = _dirs([0.0, 0.0, 0.0], np.deg2rad([16.5, 20.0, -58.0]), [5.0, 5.0, 5.0])
    pix = proj.pixels_of(p)
    assert pix[0, 0] == 0 and (pix[1:] == -1).all()


def test_uniform_projector_hdl64():
    p = CylindricalProjector.uniform(64, 768, 2.0, -24.8)
    assert p.shape == (64, 768)
    pix = p.pixels_of(_dirs([0.0, 0.0], np.deg2rad([1.9, -24.7]), [10.0, 10.0]))
    assert list(pix[:, 0]) == [0, 63]
    assert p.column_of(np.array([0.0]))[0] == 384
    cfg = PreprocessConfig(image_rows=64, image_cols=768, lidar_config="", fov_up_deg=2.0, fov_down_deg=-24.8)
    assert CylindricalProjector.from_config(cfg).shape == (64, 768)
    with pytest.raises(ValueError, match="rings"):
        CylindricalProjector.from_config(PreprocessConfig(image_rows=64))


# -- FOV crop --------------------------------------------------------------------------


def test_fov_crop_follows_a_yawed_prior(cfg):
    T = _yaw(90.0, (0.3, 0.0, -0.3))  # radar looks to the LiDAR's left
    ahead = _dirs(np.deg2rad([90.0, 90.0 + 60.0, 90.0 - 60.0, 90.0]), np.deg2rad([0, 0, 0, -25.0]), 10.0)
    ahead += T[:3, 3]
    behind = _dirs(np.deg2rad([-90.0, 0.0, 180.0, 90.0 + 75.0]), 0.0, 10.0) + T[:3, 3]
    too_high = _dirs([np.pi / 2], [np.deg2rad(40.0)], [10.0]) + T[:3, 3]
    too_far = _dirs([np.pi / 2], [0.0], [cfg.max_range_m + 5.0]) + T[:3, 3]
    pts = np.vstack([ahead, behind, too_high, too_far, [[np.nan, 0.0, 0.0]]])
    lidar = LidarFrame(stamp=1.0, points=pts, intensity=np.arange(len(pts), dtype=float),
                       ring=np.arange(len(pts)), timestamps=np.arange(len(pts)) * 0.1, num_rings=32)
    out = crop_lidar_fov(lidar, T, cfg)
    np.testing.assert_array_equal(out.intensity, np.arange(4.0))  # exactly the four points ahead
    np.testing.assert_array_equal(out.ring, np.arange(4))
    np.testing.assert_allclose(out.points, ahead)
    assert out.timestamps is not None and len(out.timestamps) == 4
    assert out.stamp == 1.0 and out.num_rings == 32
    # the same cloud with an identity prior keeps what lies within +-67.5° of the LiDAR's x axis
    out0 = crop_lidar_fov(lidar, np.eye(4), cfg)
    np.testing.assert_array_equal(out0.intensity, [2.0, 5.0])


# -- intensities -----------------------------------------------------------------------


def test_pseudo_intensity_analytic():
    # P = 20 dB -> 100 linear -> sqrt = 10; alpha 0.03 / km over d = 100 m: exp(-2 * 0.03e-3 * 100)
    v = pseudo_radar_intensity(np.array([20.0]), np.array([100.0]), 0.03)
    np.testing.assert_allclose(v, 10.0 * np.exp(-0.006), rtol=1e-12)
    assert abs(v[0] - 9.9402) < 1e-4
    np.testing.assert_allclose(pseudo_radar_intensity(np.array([0.0, 40.0]), np.array([0.0, 0.0]), 0.03), [1.0, 100.0])
    # RCS (VoD) is turned into received power by the d^4 of the radar equation first
    rf = RadarFrame(0.0, np.array([[10.0, 0, 0]]), np.zeros(1), np.array([20.0]), power_kind="rcs_dbsm")
    np.testing.assert_allclose(radar_power_db(rf), [20.0 - 40.0])


@pytest.mark.parametrize("method", ["robust_max", "log_minmax", "fixed"])
def test_normalisation_bounds(method):
    rng = np.random.default_rng(0)
    x = np.r_[rng.lognormal(2.0, 2.0, 500), 0.0, -1.0, np.nan, np.inf]
    ncfg = NormalizationConfig(method=method)
    for modality in ("lidar", "radar"):
        y = normalize_intensity(x, ncfg, modality)
        assert y.dtype == np.float32 and y.shape == x.shape
        assert np.all(np.isfinite(y)) and y.min() >= 0.0 and y.max() <= 1.0
        assert y[-2] == 0.0 and y[-1] == 0.0  # non-finite -> 0
        np.testing.assert_array_equal(y, normalize_intensity(x, ncfg, modality))  # deterministic
    assert normalize_intensity(np.zeros(0), ncfg).shape == (0,)
    assert np.all(normalize_intensity(np.full(5, np.nan), ncfg) == 0.0)
    if method == "robust_max":  # proportional below the percentile (eq. 9), saturating above it
        y = normalize_intensity(x, ncfg)
        scale = np.percentile(x[np.isfinite(x) & (x > 0)], 99.0)
        small = np.isfinite(x) & (x > 0) & (x < scale)
        np.testing.assert_allclose(y[small], x[small] / scale, rtol=1e-6)
        assert np.mean(y[np.isfinite(x) & (x > 0)] == 1.0) <= 0.02


# -- the pair --------------------------------------------------------------------------


def _empty_frames(n_lidar=0, n_radar=0, nan=False):
    fill = np.nan if nan else 0.0
    lidar = LidarFrame(0.0, np.full((n_lidar, 3), fill), np.full(n_lidar, fill), ring=np.zeros(n_lidar, int))
    radar = RadarFrame(0.0, np.full((n_radar, 3), fill), np.full(n_radar, fill), np.full(n_radar, fill))
    return lidar, radar


@pytest.mark.parametrize("n,nan", [(0, False), (50, True)])
def test_empty_and_nan_clouds(cfg, proj, n, nan):
    lidar, radar = _empty_frames(n, n, nan)
    with np.errstate(all="raise"):
        pair = preprocess_pair(lidar, radar, np.eye(4), cfg, proj)
    assert not pair.lidar_mask.any() and not pair.radar_mask.any()
    for name, arr in pair.images().items():
        assert np.all(np.isfinite(arr)), name
    assert pair.lidar_geometry.shape == (32, 675, 3) and pair.lidar_geometry.dtype == np.float32
    assert (pair.lidar_index == -1).all() and (pair.radar_index == -1).all()
    assert len(pair.lidar_points) == 0 and len(pair.radar_points) == 0
    g, i, m, pix = proj.project(np.full((4, 3), np.nan))
    assert not m.any() and (pix == -1).all()


@pytest.mark.parametrize("bad", [np.full((4, 4), np.nan), np.diag([1.0, 1.0, 1.0, np.inf]), np.eye(3),
                                 np.diag([2.0, 1.0, 1.0, 1.0])])
def test_bad_prior_raises(cfg, proj, bad):
    lidar, radar = _empty_frames(3, 3)
    with pytest.raises(ValueError, match="T_l_r_prior"):
        preprocess_pair(lidar, radar, bad, cfg, proj)
    with pytest.raises(ValueError, match="T_l_r_prior"):
        crop_lidar_fov(lidar, bad, cfg)


def test_pair_maps_radar_into_lidar_frame(cfg, proj):
    T = _yaw(0.0, (0.31, 0.0, -0.32))
    radar_pts = _dirs(np.deg2rad([0.0, 20.0]), np.deg2rad([1.0, 3.0]), [10.0, 15.0])
    radar = RadarFrame(2.0, radar_pts, np.array([-1.0, 0.5]), np.array([30.0, 20.0]))
    lidar_pts = radar_pts + T[:3, 3]
    lidar = LidarFrame(2.0, lidar_pts, np.array([100.0, 50.0]))
    pair = preprocess_pair(lidar, radar, T, cfg, proj)
    np.testing.assert_allclose(pair.radar_points, lidar_pts, atol=1e-5)
    assert pair.radar_mask.sum() == 2 and (pair.radar_mask == pair.lidar_mask).all()
    rows, cols = np.nonzero(pair.radar_mask)
    np.testing.assert_allclose(np.sort(pair.radar_doppler[rows, cols]), [-1.0, 0.5])
    np.testing.assert_allclose(pair.radar_geometry[pair.radar_mask], pair.lidar_geometry[pair.lidar_mask], atol=1e-5)
    batch = collate_pairs([pair, pair])
    assert batch["radar_geometry"].shape == (2, 32, 675, 3) and batch["T_l_r_prior"].shape == (2, 4, 4)
    torch = pytest.importorskip("torch")
    t = pair.to_torch()
    assert tuple(t["lidar_geometry"].shape) == (3, 32, 675) and t["lidar_mask"].dtype == torch.bool


# -- simulator frames ------------------------------------------------------------------


def _lidar_frame(scan) -> LidarFrame:
    C, R, _ = scan.points.shape
    pts = scan.points.reshape(-1, 3).astype(float)
    ring = np.tile(np.arange(R), C)  # points[c, r]: ring = second axis
    times = np.repeat(scan.column_times, R)
    ok = np.all(np.isfinite(pts), axis=1)
    return LidarFrame(scan.stamp, pts[ok], scan.intensity.reshape(-1)[ok].astype(float), frame_id=scan.frame_id,
                      ring=ring[ok], timestamps=times[ok], num_rings=R)


def _radar_frame(scan) -> RadarFrame:
    return RadarFrame(scan.stamp, scan.xyz.astype(float), scan.doppler.astype(float), scan.power_db.astype(float),
                      frame_id=scan.frame_id)


@pytest.fixture(scope="module")
def sim_frames():
    from ltr2_core.se3 import invert
    from ltr2_sim.simulator import Simulator
    from ltr2_sim.types import LidarScan, RadarScan

    sim = Simulator("campus-long", 0, 40, "teach")
    events = sim.advance(2.0)
    lidar = [_lidar_frame(e) for e in events if isinstance(e, LidarScan)]
    radar = [_radar_frame(e) for e in events if isinstance(e, RadarScan)]
    T_l_r = invert(sim.extrinsics.T_base_lidar) @ sim.extrinsics.T_base_radar
    return lidar, radar, T_l_r


def test_simulator_pair_radar_lands_on_lidar(sim_frames, cfg, proj):
    from scipy.ndimage import binary_dilation

    lidar, radar, T = sim_frames
    lf = lidar[-1]
    rf = min(radar, key=lambda r: abs(r.stamp - lf.stamp))
    assert abs(rf.stamp - lf.stamp) < 0.04
    pair = preprocess_pair(lf, rf, T, cfg, proj)
    assert pair.radar_mask.sum() > 100 and pair.lidar_mask.sum() > 2000
    assert len(pair.lidar_points) < 0.5 * len(lf)  # the 135° crop removes most of the sweep
    near = binary_dilation(pair.lidar_mask, np.ones((3, 3), bool))
    on = (near & pair.radar_mask).sum() / pair.radar_mask.sum()
    assert on >= 0.9, f"only {on:.2f} of the radar pixels land on or next to LiDAR pixels"
    # and at the LiDAR's range there: the true prior aligns the two geometries
    l_range = np.linalg.norm(pair.lidar_geometry, axis=2)
    l_range[~pair.lidar_mask] = np.inf
    rows, cols = np.nonzero(pair.radar_mask)
    r_range = np.linalg.norm(pair.radar_geometry[rows, cols], axis=1)
    W = proj.cols
    diffs = [np.min(np.abs(l_range[max(a - 1, 0):a + 2][:, np.arange(b - 2, b + 3) % W] - rr))
             for a, b, rr in zip(rows, cols, r_range, strict=True)]
    assert np.median(diffs) < 0.3 and np.mean(np.asarray(diffs) < 1.0) > 0.8
    for name, arr in pair.images().items():
        assert np.all(np.isfinite(arr)), name
    assert 0.0 <= pair.radar_intensity.min() and pair.radar_intensity.max() <= 1.0


def test_simulator_pseudo_radar_closer_to_lidar(sim_frames, cfg):
    from ltr2_cmr.viz import intensity_discrepancy

    lidar, radar, T = sim_frames
    # The paper's claim, scale-free: log10 of the normalised intensities, W1 in decades per
    # 2 m distance bin. Raw power falls as d^-4; pseudo radar and LiDAR as d^-2.
    d = intensity_discrepancy(radar, lidar, cfg, T_l_r_priors=T)
    assert d.space == "log" and d.bins_used >= 10
    assert d.pseudo_vs_lidar < 0.6 * d.raw_vs_lidar, d.summary()  # measured: 0.16 on this drive
    # Against the driver's dB normalised per frame, also on the normalised [0, 1] values.
    d_db = intensity_discrepancy(radar, lidar, cfg, T_l_r_priors=T, raw_kind="db", space="linear")
    assert d_db.pseudo_vs_lidar < 0.6 * d_db.raw_vs_lidar, d_db.summary()  # measured: 0.32
    # Linear raw power on [0, 1]: both radar signals sit near 0 past ~10 m, like the LiDAR, and
    # W1 there hardly separates them (0.80 here, 1.07 on a 60 m world): computed, not asserted.
    d_lin = intensity_discrepancy(radar, lidar, cfg, T_l_r_priors=T, space="linear")
    assert np.isfinite(d_lin.raw_vs_lidar) and np.isfinite(d_lin.pseudo_vs_lidar)
    assert np.all(np.isfinite(d.per_bin_pseudo) == np.isfinite(d.per_bin_raw))


def test_render_frame_figure(sim_frames, cfg, proj, tmp_path):
    from ltr2_cmr.viz import render_frame_figure

    lidar, radar, T = sim_frames
    paths = render_frame_figure(lidar[-1], radar[-1], T, tmp_path / "F.png", cfg, proj)
    assert [p.name for p in paths] == ["F.png", "F_intensity.png"]
    assert all(p.stat().st_size > 10_000 for p in paths)
