"""The robot in 3D for the logger, CRVisToolkit-style (``draw_tdcr``): pure numpy, no Rerun, no Zenoh.

Everything is vectorised over a leading batch axis (one entry per tick), so a flush of B ticks is
a handful of array operations. Units: metres. Frames: :func:`common.kinematics.backbone` (segment k's
Clarke coordinates in the tip frame of segment k-1, z along the centre line, x toward psi = 0).

- backbone: ``2 * disks + 1`` frames per segment (arc lengths ``l j / (2 disks)``).
- spacer disks: ``disks`` per segment at ``s = l j / disks``, j = 1..disks (the last one is the end
  disk, where the segment's tendons terminate), normal = the backbone tangent.
- tendons: tendon i of segment k sits at ``(d_i cos psi_i, d_i sin psi_i, 0)`` in every backbone
  frame of its segment; it runs straight from disk to disk (through the holes), from the
  segment's base (j = 0) to its end disk, so its length is close to ``l - q_i`` with the joint
  value ``q_i = layout.decode(rho)_i`` (shortening positive; equal in the limit of many disks).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.kinematics import backbone

DISKS_PER_SEGMENT = 10
"""Spacer disks per segment (CRVisToolkit's default spacing for a 70 mm segment: 7 mm)."""


@dataclass(frozen=True)
class RobotShape:
    """The fixed design the drawing needs: per segment d_ref, l and the joint locations."""

    d_ref: tuple[float, ...]
    l: tuple[float, ...]
    psi: tuple[tuple[float, ...], ...]
    d: tuple[tuple[float, ...], ...]
    disks: int = DISKS_PER_SEGMENT

    @classmethod
    def from_config(cls, config, disks: int = DISKS_PER_SEGMENT) -> "RobotShape":
        layouts = config.layouts()
        return cls(d_ref=tuple(float(x.d_ref) for x in layouts), l=tuple(s.l for s in config.segments),
                   psi=tuple(tuple(float(p) for p in x.psi) for x in layouts),
                   d=tuple(tuple(float(v) for v in x.d) for x in layouts), disks=disks)

    @property
    def K(self) -> int:
        return len(self.l)

    @property
    def points(self) -> int:
        """Backbone frames per segment."""
        return 2 * self.disks + 1

    @property
    def joints(self) -> tuple[int, ...]:
        return tuple(len(p) for p in self.psi)

    @property
    def disk_radius(self) -> float:
        return 1.3 * max(max(d) for d in self.d)


@dataclass
class RobotGeometry:
    """Drawing of B robot configurations (leading axis B everywhere)."""

    frames: np.ndarray      # (B, K, P, 4, 4) backbone frames, segment-major
    backbone: np.ndarray    # (B, K, P, 3) backbone points (one strip per segment)
    tips: np.ndarray        # (B, K, 4, 4) segment-end frames
    disk_centers: np.ndarray    # (B, K*disks, 3)
    disk_quaternions: np.ndarray  # (B, K*disks, 4) xyzw, rotating +z onto the tangent
    tendons: list[np.ndarray]   # per segment k: (B, n_k, disks + 1, 3)

    def tendon_strips(self) -> np.ndarray:
        """(B, sum n_k, disks + 1, 3): every tendon of every segment, segment-major."""
        return np.concatenate(self.tendons, axis=1)


def quaternions_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternions ``[x, y, z, w]`` of rotation matrices ``R`` (..., 3, 3) (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    trace = m00 + m11 + m22
    cand = np.stack([trace, m00, m11, m22], axis=-1)
    pick = np.argmax(cand, axis=-1)
    q = np.empty(R.shape[:-2] + (4,))
    # w largest
    s = np.sqrt(np.maximum(1.0 + trace, 1e-300)) * 2.0
    qw = np.stack([(R[..., 2, 1] - R[..., 1, 2]) / s, (R[..., 0, 2] - R[..., 2, 0]) / s,
                   (R[..., 1, 0] - R[..., 0, 1]) / s, 0.25 * s], axis=-1)
    s = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 1e-300)) * 2.0
    qx = np.stack([0.25 * s, (R[..., 0, 1] + R[..., 1, 0]) / s, (R[..., 0, 2] + R[..., 2, 0]) / s,
                   (R[..., 2, 1] - R[..., 1, 2]) / s], axis=-1)
    s = np.sqrt(np.maximum(1.0 - m00 + m11 - m22, 1e-300)) * 2.0
    qy = np.stack([(R[..., 0, 1] + R[..., 1, 0]) / s, 0.25 * s, (R[..., 1, 2] + R[..., 2, 1]) / s,
                   (R[..., 0, 2] - R[..., 2, 0]) / s], axis=-1)
    s = np.sqrt(np.maximum(1.0 - m00 - m11 + m22, 1e-300)) * 2.0
    qz = np.stack([(R[..., 0, 2] + R[..., 2, 0]) / s, (R[..., 1, 2] + R[..., 2, 1]) / s, 0.25 * s,
                   (R[..., 1, 0] - R[..., 0, 1]) / s], axis=-1)
    for i, cand_q in enumerate((qw, qx, qy, qz)):
        sel = pick == i
        q[sel] = cand_q[sel]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q


def joint_offsets(psi, d) -> np.ndarray:
    """Homogeneous joint locations in a backbone frame's x-y plane: (n, 4) rows ``[d cos psi, d sin psi, 0, 1]``."""
    psi = np.asarray(psi, dtype=np.float64)
    d = np.broadcast_to(np.asarray(d, dtype=np.float64), psi.shape)
    return np.stack([d * np.cos(psi), d * np.sin(psi), np.zeros_like(psi), np.ones_like(psi)], axis=-1)


def robot_geometry(rho: np.ndarray, shape: RobotShape) -> RobotGeometry:
    """Backbone, disks, tendons and tip frames of B configurations ``rho`` (B, K, 2) (Clarke, m)."""
    rho = np.asarray(rho, dtype=np.float64)
    if rho.ndim != 3 or rho.shape[1:] != (shape.K, 2):
        raise ValueError(f"rho has shape {rho.shape}; expected (B, {shape.K}, 2)")
    B, K, P, D = rho.shape[0], shape.K, shape.points, shape.disks
    frames = backbone(rho, np.asarray(shape.d_ref), np.asarray(shape.l), points=P).reshape(B, K, P, 4, 4)
    at_disks = frames[:, :, ::2]                     # (B, K, D + 1, 4, 4): j = 0..D
    disks = at_disks[:, :, 1:]                       # (B, K, D, 4, 4)
    tendons = []
    for k in range(K):
        offs = joint_offsets(shape.psi[k], shape.d[k])              # (n, 4)
        pts = np.einsum("bjrc,nc->bnjr", at_disks[:, k], offs)      # (B, n, D + 1, 4)
        tendons.append(pts[..., :3])
    return RobotGeometry(
        frames=frames,
        backbone=frames[..., :3, 3],
        tips=frames[:, :, -1],
        disk_centers=disks[..., :3, 3].reshape(B, K * D, 3),
        disk_quaternions=quaternions_xyzw(disks[..., :3, :3]).reshape(B, K * D, 4),
        tendons=tendons,
    )


def polyline_length(points: np.ndarray) -> np.ndarray:
    """Length of polylines (..., P, 3) (m)."""
    return np.linalg.norm(np.diff(points, axis=-2), axis=-1).sum(axis=-1)
