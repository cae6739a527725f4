"""Teach-node selection (paper Sec. III-C, Alg. 1 "Two-Stage Node Selection"; DESIGN.md §5).

Stage 1 (:func:`select_stage1`) walks the LiDAR frames forward and registers each against a
reference radar frame; the last frame that still registers becomes a node and the radar frame
nearest to it the next reference. The registration itself is a callback, so this module knows
nothing of the CMR network.

Stage 2 (:func:`refine_nodes`) fits a cubic Hermite curve through the nodes (positions with
tangents ``v_i d_i``, :func:`hermite_interpolate`), scores it against the LiDAR odometry with
``E = w_pos e_pos + w_rot e_rot`` (:func:`interpolation_errors`) and inserts the frame of
maximum 3D curvature (:func:`curvature_3d`) into every segment whose error is too large, until
the route's error meets the threshold.

Also here for the comparison table of Sec. V-E: the classic fixed distance/yaw thresholds
(:func:`select_fixed`, :data:`FIXED_THRESHOLDS`) and the EWA metric (:func:`ewa`).

Poses are ``T_route_l`` (N, 4, 4): LiDAR frames in the teach odometry frame ``route`` (x forward,
y left, z up). Pure numpy/scipy; no ROS types.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.interpolate import CubicHermiteSpline
from scipy.spatial.transform import Rotation, Slerp

#: (distance m, yaw deg) of the fixed-threshold baselines in the paper's node-selection table.
FIXED_THRESHOLDS: list[tuple[float, float]] = [(0.5, 5), (1, 10), (2, 15), (3, 30), (5, 45), (8, 60)]

_MIN_EDGE_M = 1e-9  # a curvature triple with a shorter side is degenerate (curvature 0)
_FLAT_CURVATURE = 1e-9  # 1/m; a segment whose interior is flatter than this has no curvature peak
_DISTANCE_TOL_M = 1e-9  # slack on the fixed distance threshold against float round-off
_YAW_TOL_RAD = 1e-12  # slack on the fixed yaw threshold


class NodeSelectionConfig(BaseModel):
    """Parameters of the two-stage node selection; defaults are the paper's table of parameters."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    hermite_speed_mps: float = Field(1.2, gt=0.0)  #: v_i, tangent magnitude of the Hermite curve at every node
    w_pos: float = Field(1.0, ge=0.0)  #: w_pos, weight of the position error (m per m)
    w_rot_m_per_rad: float = Field(1.15, ge=0.0)  #: w_rot, weight of the rotation error (m per rad)
    epsilon_global_m: float = Field(0.16, gt=0.0)  #: ε, refinement stops once the route's mean E is at most this
    epsilon_segment_m: float = Field(0.04, ge=0.0)  #: ε_seg, a segment with a larger mean E gets a new node
    max_refinement_rounds: int = Field(50, ge=0)  #: cap on the insertion rounds of stage 2
    stage1_max_error_m: float = Field(0.3, gt=0.0)  #: caller's stage-1 test: registration fails above this (m)
    stage1_max_error_deg: float = Field(3.0, gt=0.0)  #: caller's stage-1 test: ... or above this rotation (deg)
    stage1_stride: int = Field(1, ge=1)  #: stage 1 tests every k-th LiDAR frame
    stage1_min_gap_frames: int = Field(1, ge=1)  #: stage 1 never places two nodes closer than this many frames
    #: Beyond the paper: stage 1 never lets a node's reach exceed this distance (m) or rotation (deg)
    #: from it (None: no cap). A network that regresses toward its prior passes the stage-1 test
    #: from an accurate prior far beyond the offsets it was trained on (0-5 m for the small CMR)
    #: and left 9 m gaps across turns, where the repeat then failed; the cap keeps every repeat
    #: frame inside the range the network learned.
    max_node_gap_m: float | None = Field(3.0, gt=0.0)
    max_node_gap_deg: float | None = Field(20.0, gt=0.0)


# --------------------------------------------------------------------------- geometry


def curvature_3d(positions: np.ndarray) -> np.ndarray:
    """Menger curvature (1/m) at every frame from its two neighbours; (N, 3) -> (N,).

    The paper's eq. (3D curvature), ``|a × b| / (|a| |b| |a + b|)`` with ``a = p_i - p_{i-1}``,
    ``b = p_{i+1} - p_i``, equals ``1 / (2R)`` for the circumradius ``R = abc / (4·area)`` of the
    triangle (``|a × b| = 2·area``). We return twice it, ``1/R``, so that points on a circle of
    radius r have curvature 1/r; the factor does not move the argmax that Alg. 1 uses. The two
    ends and degenerate triples (a side shorter than 1 nm: repeated points, standstill, a
    reversal onto the previous point) get 0, never NaN or inf.
    """
    p = np.asarray(positions, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"positions must be (N, 3), got {p.shape}")
    c = np.zeros(len(p))
    if len(p) < 3:
        return c
    a = p[1:-1] - p[:-2]
    b = p[2:] - p[1:-1]
    la = np.linalg.norm(a, axis=1)
    lb = np.linalg.norm(b, axis=1)
    lab = np.linalg.norm(p[2:] - p[:-2], axis=1)
    ok = (la > _MIN_EDGE_M) & (lb > _MIN_EDGE_M) & (lab > _MIN_EDGE_M)
    cross = np.linalg.norm(np.cross(a, b), axis=1)
    c[1:-1][ok] = 2.0 * cross[ok] / (la[ok] * lb[ok] * lab[ok])
    return c


def _check_stamps(stamps: np.ndarray, name: str) -> np.ndarray:
    t = np.asarray(stamps, dtype=float)
    if t.ndim != 1 or len(t) == 0:
        raise ValueError(f"{name} must be a non-empty 1-D array, got shape {t.shape}")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0.0):
        raise ValueError(f"{name} must be finite and strictly increasing")
    return t


def _check_poses(T: np.ndarray, n: int, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape != (n, 4, 4):
        raise ValueError(f"{name} must be ({n}, 4, 4), got {T.shape}")
    return T


def hermite_position_spline(stamps_nodes: np.ndarray, T_nodes: np.ndarray, speed: float) -> CubicHermiteSpline:
    """Piecewise cubic Hermite curve s(t) through the node positions, ṡ(t_k) = speed · d_k.

    ``d_k`` is the unit forward (x) axis of node k's rotation. Needs at least two nodes.
    """
    t = _check_stamps(stamps_nodes, "stamps_nodes")
    T = _check_poses(T_nodes, len(t), "T_nodes")
    if len(t) < 2:
        raise ValueError("a Hermite spline needs at least two nodes")
    d = T[:, :3, 0] / np.linalg.norm(T[:, :3, 0], axis=1, keepdims=True)
    return CubicHermiteSpline(t, T[:, :3, 3], float(speed) * d, axis=0, extrapolate=False)


def hermite_interpolate(
    stamps_nodes: np.ndarray, T_nodes: np.ndarray, stamps_query: np.ndarray, speed: float
) -> np.ndarray:
    """Poses (M, 4, 4) on the node trajectory at ``stamps_query``; queries outside the nodes clamp.

    Position: per segment [t_k, t_{k+1}] the cubic Hermite curve with s(t_k) = P_k,
    ṡ(t_k) = speed·d_k, s(t_{k+1}) = P_{k+1}, ṡ(t_{k+1}) = speed·d_{k+1} (one scipy spline over
    all nodes, piecewise by construction). Orientation: SLERP between the node rotations. The
    paper constrains only positions and directions; SLERP keeps the orientation continuous and
    exact at the nodes without tying it to the curve's tangent (a LiDAR need not face forward).
    """
    t = _check_stamps(stamps_nodes, "stamps_nodes")
    T = _check_poses(T_nodes, len(t), "T_nodes")
    tq = np.atleast_1d(np.asarray(stamps_query, dtype=float))
    out = np.tile(np.eye(4), (len(tq), 1, 1))
    if len(t) == 1:
        out[:] = T[0]
        return out
    tc = np.clip(tq, t[0], t[-1])
    out[:, :3, 3] = hermite_position_spline(t, T, speed)(tc)
    out[:, :3, :3] = Slerp(t, Rotation.from_matrix(T[:, :3, :3]))(tc).as_matrix()
    return out


def interpolation_errors(
    stamps_nodes: np.ndarray,
    T_nodes: np.ndarray,
    stamps_odom: np.ndarray,
    T_odom: np.ndarray,
    cfg: NodeSelectionConfig | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Total error E (M,), position error e_pos (m) and rotation error e_rot (rad) at the odometry.

    ``e_pos = |s(t) - p(t)|``, ``e_rot = |log(R_intp(t)ᵀ R_orig(t))^∨|``,
    ``E = w_pos e_pos + w_rot e_rot`` (paper eq. "total error").
    """
    cfg = cfg or NodeSelectionConfig()
    t = np.atleast_1d(np.asarray(stamps_odom, dtype=float))
    T_orig = _check_poses(T_odom, len(t), "T_odom")
    T_intp = hermite_interpolate(stamps_nodes, T_nodes, t, cfg.hermite_speed_mps)
    e_pos = np.linalg.norm(T_intp[:, :3, 3] - T_orig[:, :3, 3], axis=1)
    R_intp = Rotation.from_matrix(T_intp[:, :3, :3])
    R_orig = Rotation.from_matrix(T_orig[:, :3, :3])
    e_rot = (R_intp.inv() * R_orig).magnitude()
    return cfg.w_pos * e_pos + cfg.w_rot_m_per_rad * e_rot, e_pos, e_rot


# --------------------------------------------------------------------------- stage 2


def _segment_means(E: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """Mean of E over the frames nodes[k] .. nodes[k+1] (both ends included) for every segment."""
    cs = np.concatenate([[0.0], np.cumsum(E)])
    a, b = nodes[:-1], nodes[1:]
    return (cs[b + 1] - cs[a]) / (b - a + 1)


def refine_nodes(
    node_idx: Sequence[int] | np.ndarray,
    stamps: np.ndarray,
    T: np.ndarray,
    cfg: NodeSelectionConfig | None = None,
) -> tuple[list[int], dict[str, Any]]:
    """Stage 2 of Alg. 1: insert maximum-curvature frames until the interpolation error is small.

    ``node_idx``: sorted frame indices including the first (0) and last (N-1) frame; ``stamps``
    (N,) and ``T`` (N, 4, 4) are every LiDAR frame's time and odometry pose. Each round scores the
    Hermite/SLERP trajectory through the nodes against all frames. The segment error ε_k is the
    mean E over the frames in [t_k, t_{k+1}]; the global error the mean E over the route. While
    the global error exceeds ε, every segment with ε_k > ε_seg gets its interior frame of maximum
    :func:`curvature_3d`; segments without an interior frame are left. Stops when the error is
    met, nothing can be inserted, or after ``max_refinement_rounds`` rounds.

    Returns the new sorted node indices and a report: ``rounds`` (insertion rounds run),
    ``global_error_m`` (before each round and after the last: rounds + 1 values), ``inserted``,
    ``final_segment_errors_m``, ``converged`` (global error ≤ ε) and ``stop_reason``.
    """
    cfg = cfg or NodeSelectionConfig()
    t = _check_stamps(stamps, "stamps")
    T = _check_poses(T, len(t), "T")
    n = len(t)
    nodes = np.asarray(node_idx, dtype=int)
    if nodes.ndim != 1 or np.any(np.diff(nodes) <= 0):
        raise ValueError("node_idx must be a sorted 1-D sequence of unique frame indices")
    if n < 2 or nodes[0] != 0 or nodes[-1] != n - 1:
        raise ValueError(f"node_idx must include the first (0) and last ({n - 1}) frame")

    curvature = curvature_3d(T[:, :3, 3])
    initial = len(nodes)
    history: list[float] = []
    rounds = 0
    while True:
        E, _, _ = interpolation_errors(t[nodes], T[nodes], t, T, cfg)
        seg = _segment_means(E, nodes)
        # Alg. 1 sums the segment errors into GlobalError; a sum grows with the route's length
        # (a 1.3 km route's segments could never sum to 0.16 m), so we read it as the mean E
        # over the route (DESIGN.md §5), which a per-frame threshold ε can be compared against.
        global_error = float(np.mean(E))
        history.append(global_error)
        if global_error <= cfg.epsilon_global_m:
            reason = "converged"
            break
        if rounds >= cfg.max_refinement_rounds:
            reason = "max_rounds"
            break
        new: list[int] = []
        for k in np.flatnonzero(seg > cfg.epsilon_segment_m):
            a, b = int(nodes[k]), int(nodes[k + 1])
            if b - a < 2:
                continue  # no interior frame
            c = curvature[a + 1 : b]
            # Beyond the paper: a flat interior (straight line, standstill) has no curvature peak;
            # argmax would pick the first frame, so take the frame of largest error instead.
            score = c if c.max() > _FLAT_CURVATURE else E[a + 1 : b]
            new.append(a + 1 + int(np.argmax(score)))
        if not new:
            reason = "nothing_to_insert"
            break
        nodes = np.union1d(nodes, new)
        rounds += 1

    report: dict[str, Any] = {
        "rounds": rounds,
        "global_error_m": history,
        "inserted": int(len(nodes) - initial),
        "final_segment_errors_m": [float(x) for x in seg],
        "converged": reason == "converged",
        "stop_reason": reason,
    }
    return [int(i) for i in nodes], report


# --------------------------------------------------------------------------- stage 1


def select_stage1(
    n_frames: int,
    nearest_radar_of_frame: Callable[[int], int],
    registration_ok: Callable[[int, int], bool],
    cfg: NodeSelectionConfig | None = None,
    progress: Callable[[int], None] | None = None,
    poses: np.ndarray | None = None,
) -> list[int]:
    """Stage 1 of Alg. 1: sparse nodes where cross-modal registration to the reference breaks.

    Nodes start as {0, N-1} with the radar frame nearest to frame 0 as the reference j. Frames
    i are tested forward (every ``stage1_stride``-th) with ``registration_ok(i, j)``; on a failure
    the last frame that registered (i - stride) becomes a node, but at least
    ``stage1_min_gap_frames`` after the current node (with the default 1: if i - stride is the
    current node, i itself), so the walk always advances. The radar frame nearest to the new node
    becomes the reference and the walk goes on from there until N-1. ``progress(i)`` is called
    with every tested frame. With ``poses`` (N, 4, 4), a frame farther than ``max_node_gap_m`` /
    ``max_node_gap_deg`` from the current node fails without a registration. Returns the sorted
    unique frame indices.
    """
    cfg = cfg or NodeSelectionConfig()
    n = int(n_frames)
    if n < 1:
        raise ValueError("n_frames must be at least 1")
    if poses is not None:
        poses = _check_poses(poses, n, "poses")

    def beyond_cap(a: int, b: int) -> bool:
        if poses is None:
            return False
        D = np.linalg.inv(poses[a]) @ poses[b]
        if cfg.max_node_gap_m is not None and float(np.linalg.norm(D[:3, 3])) > cfg.max_node_gap_m:
            return True
        angle = float(np.degrees(Rotation.from_matrix(D[:3, :3]).magnitude()))
        return cfg.max_node_gap_deg is not None and angle > cfg.max_node_gap_deg
    stride, gap = cfg.stage1_stride, cfg.stage1_min_gap_frames
    nodes = {0, n - 1}
    current = 0
    j = nearest_radar_of_frame(0)
    i = current + stride
    while i < n - 1:
        if progress is not None:
            progress(i)
        if not beyond_cap(current, i) and registration_ok(i, j):
            i += stride
            continue
        node = i - stride
        if node < current + gap:
            node = max(i, current + gap)
        if node >= n - 1:
            break
        nodes.add(node)
        current = node
        j = nearest_radar_of_frame(node)
        i = current + stride
    return sorted(nodes)


def select_two_stage(
    stamps: np.ndarray,
    T: np.ndarray,
    nearest_radar_of_frame: Callable[[int], int],
    registration_ok: Callable[[int, int], bool],
    cfg: NodeSelectionConfig | None = None,
    progress: Callable[[int], None] | None = None,
) -> tuple[list[int], dict[str, Any]]:
    """Alg. 1 end to end: :func:`select_stage1` then :func:`refine_nodes` over the frames.

    The report holds ``stage1_nodes`` and ``stage2_nodes`` (counts after each stage),
    ``stage1_node_idx`` and ``refinement`` (the report of :func:`refine_nodes`).
    """
    cfg = cfg or NodeSelectionConfig()
    n = len(np.asarray(stamps))
    initial = select_stage1(n, nearest_radar_of_frame, registration_ok, cfg, progress)
    nodes, refinement = refine_nodes(initial, stamps, T, cfg)
    report = {
        "stage1_nodes": len(initial),
        "stage2_nodes": len(nodes),
        "stage1_node_idx": initial,
        "refinement": refinement,
    }
    return nodes, report


def replace_unusable_nodes(
    nodes: Sequence[int], why_unusable: Callable[[int], str | None], search_frames: int, n_frames: int
) -> tuple[list[int], list[dict[str, Any]]]:
    """Nodes whose scan the repeat's registration cannot use, moved to a usable frame nearby.

    Beyond the paper. Stage 1's confirmation and reach cap and stage 2's insertions can all
    place a node on a frame never registered as a target itself, and a sweep can leave the
    radar's sector nearly empty (a ramp's crest: ``slopes`` seed 101, docs/teach.md): every repeat
    frame that targets such a node fails. ``why_unusable(i)``
    is ``None`` for a usable frame i and the reason otherwise. Each unusable node moves to the
    nearest usable frame at most ``search_frames`` away (the earlier one on a tie) strictly
    between its neighbouring nodes and inside ``[0, n_frames)``; with none, an inner node is
    dropped and the first and last nodes stay (the route must keep its ends; the repeat
    stands in for them).
    Returns the nodes and one record per unusable node: ``frame``, ``reason``, ``moved_to``
    (``None`` when dropped or kept) and ``action`` ("moved", "dropped" or "kept").
    """
    nodes = [int(i) for i in nodes]
    if search_frames < 0:
        raise ValueError(f"search_frames must be >= 0, got {search_frames}")
    out: list[int] = []
    records: list[dict[str, Any]] = []
    for k, i in enumerate(nodes):
        reason = why_unusable(i)
        if reason is None:
            out.append(i)
            continue
        lo = out[-1] if out else -1  # the previous node as kept, the next one as selected
        hi = nodes[k + 1] if k + 1 < len(nodes) else None
        first_or_last = k == 0 or k == len(nodes) - 1
        found = None
        for step in range(1, search_frames + 1):
            for j in (i - step, i + step):
                if j <= lo or j >= (n_frames if hi is None else hi):
                    continue
                if why_unusable(j) is None:
                    found = j
                    break
            if found is not None:
                break
        if found is not None:
            out.append(found)
            records.append({"frame": i, "reason": reason, "moved_to": found, "action": "moved"})
        elif first_or_last:
            out.append(i)
            records.append({"frame": i, "reason": reason, "moved_to": None, "action": "kept"})
        else:
            records.append({"frame": i, "reason": reason, "moved_to": None, "action": "dropped"})
    return out, records


# --------------------------------------------------------------------------- baselines and metric


def select_fixed(T: np.ndarray, distance_m: float, yaw_deg: float) -> list[int]:
    """Classic fixed-threshold nodes: travelled path distance ≥ distance_m or |yaw change| ≥ yaw_deg.

    Both are measured from the last node (path distance along the frame positions; yaw about z,
    wrapped to (-180°, 180°]). The first and last frame are always nodes.
    """
    T = np.asarray(T, dtype=float)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) == 0:
        raise ValueError(f"T must be (N, 4, 4) with N >= 1, got {T.shape}")
    n = len(T)
    steps = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    path = np.concatenate([[0.0], np.cumsum(steps)])
    yaw = np.arctan2(T[:, 1, 0], T[:, 0, 0])
    yaw_limit = math.radians(yaw_deg)
    nodes = [0]
    last = 0
    for i in range(1, n - 1):
        dyaw = abs(math.remainder(yaw[i] - yaw[last], 2.0 * math.pi))
        if path[i] - path[last] >= distance_m - _DISTANCE_TOL_M or dyaw >= yaw_limit - _YAW_TOL_RAD:
            nodes.append(i)
            last = i
    if n > 1:
        nodes.append(n - 1)
    return nodes


def ewa(error: float, n_nodes: int, e0: float = 1.0) -> float:
    """Error-weighted accuracy of Sec. V-E: ``1 / ((error / e0) · ln N)``, natural log.

    ``e0`` carries the error's unit (1 m for ATE, 1° for YAE). NaN when error ≤ 0, N ≤ 1, e0 ≤ 0
    or any input is not finite.
    """
    values = (float(error), float(n_nodes), float(e0))
    if not all(math.isfinite(v) for v in values) or error <= 0 or n_nodes <= 1 or e0 <= 0:
        return math.nan
    return 1.0 / ((error / e0) * math.log(n_nodes))
