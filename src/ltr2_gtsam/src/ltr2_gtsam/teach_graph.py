"""Teach pose graph (paper Sec. III-C): LiDAR nodes in the route frame, odometry edges between them.

Nodes are the teach LiDAR frames selected as nodes, as Pose3 variables ``x_i`` = ``T_route_node_i``
(route = the teach odometry frame). Consecutive nodes are joined by a BetweenFactorPose3 holding
the LiDAR-odometry relative transform ``T_{i-1}_i = inv(T_route_{i-1}) T_route_i``; node 0 gets a
tight prior (it defines the route frame). A later loop closure adds further between factors
(:meth:`TeachGraph.add_loop`) and :meth:`TeachGraph.optimize` redistributes the drift.

Edge noise when the odometry gives no covariance: sigmas grow linearly with the edge length L
(odometry drift is roughly proportional to distance travelled),
``sigma = max(floor, per_m * L)`` per axis, with ``edge_sigma_per_m_rot_rad`` = 0.002 rad/m,
``edge_sigma_per_m_trans_m`` = 0.01 m/m and floors 1e-3 (rad, m) so a very short or pure-rotation
edge is never treated as exact.

g2o: :meth:`TeachGraph.write_g2o` writes the same ``VERTEX_SE3:QUAT`` / ``EDGE_SE3:QUAT`` lines as
``gtsam.writeG2o`` but with 17 significant digits (gtsam's writer keeps 6, which loses about 1e-5 m
on a route tens of metres long); :meth:`TeachGraph.read_g2o` reads with ``gtsam.readG2o(path, True)``
and so also reads files written by ``gtsam.writeG2o``. The node-0 prior is not part of the format
and is re-added from the config on reading.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, PositiveFloat, PositiveInt

from ltr2_core.se3 import invert
from ltr2_gtsam.noise import (
    RobustKind,
    covariance_from_sigmas,
    covariance_of,
    gaussian_from_covariance,
    gaussian_from_sigmas,
    gtsam_to_ros_covariance,
    robust,
)


class TeachGraphConfig(BaseModel):
    """Noise and solver settings of the teach graph (sigmas in rad and m, GTSAM order)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    prior_sigma_rot_rad: PositiveFloat = 1e-6
    prior_sigma_trans_m: PositiveFloat = 1e-6
    edge_sigma_per_m_rot_rad: PositiveFloat = 0.002
    edge_sigma_per_m_trans_m: PositiveFloat = 0.01
    edge_sigma_floor_rot_rad: PositiveFloat = 1e-3
    edge_sigma_floor_trans_m: PositiveFloat = 1e-3
    loop_sigma_rot_rad: PositiveFloat = 0.01
    loop_sigma_trans_m: PositiveFloat = 0.05
    loop_robust_kernel: RobustKind = "none"
    loop_robust_k: PositiveFloat = 1.345
    max_iterations: PositiveInt = 100
    relative_error_tol: PositiveFloat = 1e-10
    absolute_error_tol: PositiveFloat = 1e-12


@dataclass
class OptimizeReport:
    """Outcome of one LM run: graph error (0.5 * sum of whitened squares) before/after, iterations, poses."""

    initial_error: float
    final_error: float
    iterations: int
    poses: np.ndarray  # (K, 4, 4) T_route_node


def node_key(i: int) -> int:
    """GTSAM key of teach node i."""
    return gtsam.symbol("x", int(i))


def relative_transforms(T_route_nodes: np.ndarray) -> np.ndarray:
    """``T_{i-1}_i = inv(T_{i-1}) @ T_i`` for consecutive poses: (K, 4, 4) -> (K-1, 4, 4)."""
    T = np.asarray(T_route_nodes, dtype=float)
    return invert(T[:-1]) @ T[1:]


def chain(T_route_first: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Dead reckoning: compose edges from a first pose, the inverse of :func:`relative_transforms`."""
    out = [np.asarray(T_route_first, dtype=float)]
    for E in np.asarray(edges, dtype=float):
        out.append(out[-1] @ E)
    return np.stack(out)


@dataclass
class _Edge:
    i: int
    j: int
    T_i_j: np.ndarray
    cov: np.ndarray  # GTSAM order


class TeachGraph:
    """Pose graph of the teach nodes; build with :meth:`from_odometry` or :meth:`read_g2o`."""

    def __init__(self, T_route_nodes: np.ndarray, cfg: TeachGraphConfig | None = None) -> None:
        T = np.asarray(T_route_nodes, dtype=float)
        if T.ndim != 3 or T.shape[1:] != (4, 4) or T.shape[0] < 1:
            raise ValueError(f"T_route_nodes must be (K, 4, 4), got {T.shape}")
        self.cfg = cfg or TeachGraphConfig()
        self._initial = T.copy()
        self._estimate: np.ndarray | None = None
        self._odometry: list[_Edge] = []
        self._loops: list[_Edge] = []

    # -- construction -------------------------------------------------------------------------

    @classmethod
    def from_odometry(
        cls,
        T_route_nodes: np.ndarray,
        edge_covariances: np.ndarray | None = None,
        cfg: TeachGraphConfig | None = None,
    ) -> TeachGraph:
        """Graph from node poses (K, 4, 4) out of the odometry, edge covariances (K-1, 6, 6) GTSAM order or None.

        The poses are also the initial values; with ``None`` the edge sigmas come from the edge
        lengths (module docstring).
        """
        g = cls(T_route_nodes, cfg)
        edges = relative_transforms(g._initial)
        if edge_covariances is not None:
            covs = np.asarray(edge_covariances, dtype=float)
            if covs.shape != (len(edges), 6, 6):
                raise ValueError(f"edge_covariances must be ({len(edges)}, 6, 6), got {covs.shape}")
        else:
            covs = np.stack([g.default_edge_covariance(E) for E in edges]) if len(edges) else np.zeros((0, 6, 6))
        for i, (E, C) in enumerate(zip(edges, covs, strict=True)):
            gaussian_from_covariance(C)  # validate now, not at optimisation time
            g._odometry.append(_Edge(i, i + 1, E, C.copy()))
        return g

    def default_edge_covariance(self, T_i_j: np.ndarray) -> np.ndarray:
        """Length-scaled diagonal covariance of an odometry edge (GTSAM order)."""
        c = self.cfg
        length = float(np.linalg.norm(np.asarray(T_i_j)[:3, 3]))
        rot = max(c.edge_sigma_floor_rot_rad, c.edge_sigma_per_m_rot_rad * length)
        trans = max(c.edge_sigma_floor_trans_m, c.edge_sigma_per_m_trans_m * length)
        return covariance_from_sigmas(rot, trans)

    def add_loop(self, i: int, j: int, T_i_j: np.ndarray, cov: np.ndarray | None = None) -> None:
        """Extra between factor (loop closure) ``T_i_j`` = pose of node j in node i; cov GTSAM order.

        Without ``cov`` the config's loop sigmas are used; ``loop_robust_kernel`` wraps it.
        """
        K = self.num_nodes
        if not (0 <= i < K and 0 <= j < K) or i == j:
            raise ValueError(f"loop ({i}, {j}) must join two different nodes of 0..{K - 1}")
        C = covariance_from_sigmas(self.cfg.loop_sigma_rot_rad, self.cfg.loop_sigma_trans_m) if cov is None else cov
        C = np.asarray(C, dtype=float)
        gaussian_from_covariance(C)
        self._loops.append(_Edge(int(i), int(j), np.asarray(T_i_j, dtype=float).copy(), C.copy()))
        self._estimate = None

    # -- graph ----------------------------------------------------------------------------------

    @property
    def num_nodes(self) -> int:
        return int(self._initial.shape[0])

    @property
    def num_loops(self) -> int:
        return len(self._loops)

    def _prior_noise(self) -> gtsam.noiseModel.Base:
        return gaussian_from_sigmas(self.cfg.prior_sigma_rot_rad, self.cfg.prior_sigma_trans_m)

    def _loop_noise(self, cov: np.ndarray) -> gtsam.noiseModel.Base:
        return robust(gaussian_from_covariance(cov), self.cfg.loop_robust_kernel, self.cfg.loop_robust_k)

    def factor_graph(self) -> gtsam.NonlinearFactorGraph:
        """The nonlinear factor graph: node-0 prior, odometry edges, loops."""
        graph = gtsam.NonlinearFactorGraph()
        graph.add(gtsam.PriorFactorPose3(node_key(0), gtsam.Pose3(self._initial[0]), self._prior_noise()))
        for e in self._odometry:
            noise = gaussian_from_covariance(e.cov)
            graph.add(gtsam.BetweenFactorPose3(node_key(e.i), node_key(e.j), gtsam.Pose3(e.T_i_j), noise))
        for e in self._loops:
            noise = self._loop_noise(e.cov)
            graph.add(gtsam.BetweenFactorPose3(node_key(e.i), node_key(e.j), gtsam.Pose3(e.T_i_j), noise))
        return graph

    @staticmethod
    def _values(T: np.ndarray) -> gtsam.Values:
        values = gtsam.Values()
        for i, Ti in enumerate(T):
            values.insert(node_key(i), gtsam.Pose3(Ti))
        return values

    @staticmethod
    def _poses(values: gtsam.Values, K: int) -> np.ndarray:
        return np.stack([values.atPose3(node_key(i)).matrix() for i in range(K)])

    def poses(self) -> np.ndarray:
        """Current node poses (K, 4, 4): the optimised ones after :meth:`optimize`, else the initial ones."""
        return (self._estimate if self._estimate is not None else self._initial).copy()

    def initial_poses(self) -> np.ndarray:
        """The poses the graph was built from (odometry, or the g2o vertices)."""
        return self._initial.copy()

    def edges(self) -> np.ndarray:
        """Odometry edge measurements (K-1, 4, 4), ``T_{i-1}_i``.

        For a graph from :meth:`from_odometry` these are ``inv(T_{i-1}) T_i`` of the input poses.
        """
        if not self._odometry:
            return np.zeros((0, 4, 4))
        return np.stack([e.T_i_j for e in self._odometry])

    def edge_covariances(self) -> np.ndarray:
        """Covariances (K-1, 6, 6, GTSAM order) of the odometry edges."""
        if not self._odometry:
            return np.zeros((0, 6, 6))
        return np.stack([e.cov for e in self._odometry])

    def loops(self) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
        """Loop closures as ``(i, j, T_i_j, cov GTSAM order)``."""
        return [(e.i, e.j, e.T_i_j.copy(), e.cov.copy()) for e in self._loops]

    # -- solve ----------------------------------------------------------------------------------

    def optimize(self) -> OptimizeReport:
        """Levenberg-Marquardt from the initial poses; the result becomes :meth:`poses`."""
        graph = self.factor_graph()
        initial = self._values(self._initial)
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.cfg.max_iterations)
        params.setRelativeErrorTol(self.cfg.relative_error_tol)
        params.setAbsoluteErrorTol(self.cfg.absolute_error_tol)
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
        initial_error = float(graph.error(initial))
        result = optimizer.optimize()
        self._estimate = self._poses(result, self.num_nodes)
        return OptimizeReport(
            initial_error=initial_error,
            final_error=float(graph.error(result)),
            iterations=int(optimizer.iterations()),
            poses=self._estimate.copy(),
        )

    def marginal_covariances(self) -> np.ndarray:
        """Marginal covariance (K, 6, 6, GTSAM order, in each node's own frame) at :meth:`poses`."""
        marginals = gtsam.Marginals(self.factor_graph(), self._values(self.poses()))
        return np.stack([marginals.marginalCovariance(node_key(i)) for i in range(self.num_nodes)])

    # -- g2o --------------------------------------------------------------------------------------

    def write_g2o(self, path: str | Path) -> None:
        """Write vertices (current :meth:`poses`) and all between factors in g2o 3D format, full precision."""

        def pose_fields(T: np.ndarray) -> list[float]:
            P = gtsam.Pose3(T)
            q = P.rotation().toQuaternion()
            t = P.translation()
            return [t[0], t[1], t[2], q.x(), q.y(), q.z(), q.w()]

        def fmt(vals) -> str:
            return " ".join(f"{float(v):.17g}" for v in vals)

        lines = [f"VERTEX_SE3:QUAT {i} {fmt(pose_fields(T))}" for i, T in enumerate(self.poses())]
        for e in self._odometry + self._loops:
            info = np.linalg.inv(gtsam_to_ros_covariance(e.cov))  # g2o is translation first
            info = 0.5 * (info + info.T)
            upper = info[np.triu_indices(6)]
            lines.append(f"EDGE_SE3:QUAT {e.i} {e.j} {fmt(pose_fields(e.T_i_j))} {fmt(upper)}")
        Path(path).write_text("\n".join(lines) + "\n")

    @classmethod
    def read_g2o(cls, path: str | Path, cfg: TeachGraphConfig | None = None) -> TeachGraph:
        """Graph from a g2o 3D file (``gtsam.readG2o(path, True)``); vertex ids must be 0..K-1.

        Edge ``(i, i+1)`` (its first occurrence) is odometry, every other edge a loop; the
        vertices become the initial poses.
        """
        graph, values = gtsam.readG2o(str(path), True)
        ids = sorted(int(k) for k in values.keys())
        if ids != list(range(len(ids))) or not ids:
            raise ValueError(f"{path}: vertex ids must be 0..K-1, got {ids[:5]}...")
        T = np.stack([values.atPose3(i).matrix() for i in ids])
        g = cls(T, cfg)
        odometry: dict[int, _Edge] = {}
        for idx in range(graph.size()):
            f = graph.at(idx)
            if f is None:
                continue
            if not isinstance(f, gtsam.BetweenFactorPose3):
                raise ValueError(f"{path}: unexpected factor type {type(f).__name__}")
            i, j = (int(k) for k in f.keys())
            edge = _Edge(i, j, f.measured().matrix(), covariance_of(f.noiseModel()))
            if j == i + 1 and i not in odometry:
                odometry[i] = edge
            else:
                g._loops.append(edge)
        missing = [i for i in range(len(ids) - 1) if i not in odometry]
        if missing:
            raise ValueError(f"{path}: no odometry edge out of node(s) {missing[:5]}")
        g._odometry = [odometry[i] for i in range(len(ids) - 1)]
        return g
