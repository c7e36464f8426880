"""Cameras (as data) and finger-pad tactile sensing.

Cameras render through TinyRenderer (CPU). A camera is either fixed in the world (eye, target, up) or
mounted on the Panda hand (eye, target, up given in the ``panda_hand`` frame, so it moves with the wrist).

Tactile: each finger pad is a ``TAXEL_ROWS x TAXEL_COLS`` grid over the pad face; every contact point
on the finger adds its normal force to the taxel under it (points outside the pad clamp to its edge).
Per pad the vector is [taxels row-major (row 0 at the fingertip, column 0 at the hand's -x side), net
normal force, shear along the hand x axis, shear along the finger (hand z, toward the tip)], in N.
Shear is the friction force the part applies to the pad (sum over points). Left pad first.
A flat box face on the pad is reported by PyBullet as the patch's corner points only, so the force is
spread over the taxels of the patch (see ``_spread``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from cmaskill_sim import names
from cmaskill_sim.assets_gen import COLORS, FINGER_LEN, PAD_HALF_X, PAD_LEN
from cmaskill_sim.bullet import BulletSim, Contact
from cmaskill_sim.geometry import quat_to_matrix, transform_point
from cmaskill_sim.robot import LEFT_FINGER, RIGHT_FINGER, VISUAL_IS_COLLISION_LINKS, PandaRobot

# The workspace table is painted into the background (it has no visual shape; see BulletSim.render).
TABLE_RGB = np.array([int(round(255 * float(c))) for c in COLORS["table"].split()[:3]], dtype=np.uint8)


@dataclass(frozen=True)
class CameraSpec:
    """A pinhole camera. ``mount`` is ``"world"`` or ``"hand"`` (coordinates in that frame)."""

    name: str
    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float]
    fov_deg: float
    mount: str = "world"
    near: float = 0.02
    far: float = 3.0

    def to_dict(self) -> dict:
        return asdict(self)


# Front camera: in front of the table looking back at the robot; it sees the legs, the top and the
# fixture. Wrist camera: beside the hand, looking along the fingers at the grasp point.
DEFAULT_CAMERAS: dict[str, CameraSpec] = {
    names.FRONT_RGB: CameraSpec(names.FRONT_RGB, (0.95, 0.0, 0.62), (0.50, 0.0, 0.0), (-1.0, 0.0, 1.0), 45.0),
    names.WRIST_RGB: CameraSpec(
        names.WRIST_RGB, (0.12, 0.0, 0.03), (0.0, 0.0, 0.14), (1.0, 0.0, 1.2), 70.0, mount="hand", near=0.01
    ),
}


# Frustum culling margins: AABBs grown by this (m), the frustum's side planes widened by this fraction.
_CULL_PAD = 0.005
_CULL_WIDEN = 0.05


class Camera:
    """Renders one ``CameraSpec`` at a fixed image size.

    Panda links entirely outside the view frustum (by their collision AABB, with a margin) are hidden
    for the render (alpha 0: TinyRenderer then skips their triangles; most of the arm is out of the wrist
    camera's view and its base out of the front one's), and shown again right after, so the images are
    the same as without culling, bit for bit, and every render elsewhere sees the whole robot.
    """

    def __init__(
        self,
        sim: BulletSim,
        spec: CameraSpec,
        width: int,
        height: int,
        robot: PandaRobot | None,
        cull: bool = True,
    ) -> None:
        self.sim, self.spec, self.width, self.height, self.robot = sim, spec, width, height, robot
        self.proj = sim.projection_matrix(spec.fov_deg, width / height, spec.near, spec.far)
        self._static_view = sim.view_matrix(spec.eye, spec.target, spec.up) if spec.mount == "world" else None
        self._proj_m = np.array(self.proj, dtype=np.float64).reshape(4, 4).T  # PyBullet: column-major
        self._cull_links: list[int] = []
        self._static_planes: np.ndarray | None = None
        if cull and robot is not None:
            colors = sim.link_colors(robot.body)
            self._cull_links = [link for link in VISUAL_IS_COLLISION_LINKS if link in colors]
            self._colors = [colors[link] for link in self._cull_links]

    def _outside(self, view: list[float]) -> list[int]:
        """Indices into ``_cull_links`` of the links whose padded AABB lies outside one frustum plane."""
        box = self.sim.link_aabbs(self.robot.body, self._cull_links)  # (n, 2, 3)
        centre = 0.5 * (box[:, 0] + box[:, 1])
        half = 0.5 * (box[:, 1] - box[:, 0]) + _CULL_PAD
        if view is self._static_view and self._static_planes is not None:
            planes = self._static_planes
        else:
            m = self._proj_m @ np.array(view, dtype=np.float64).reshape(4, 4).T  # world -> clip
            # Clip-space half-spaces a . (x, y, z, 1) >= 0 (valid behind the camera too): left, right,
            # bottom, top (widened), near. A box is outside a plane when its highest corner is below it.
            w = (1.0 + _CULL_WIDEN) * m[3]
            planes = np.stack([w + m[0], w - m[0], w + m[1], w - m[1], m[3] + m[2]])  # (5, 4)
            if view is self._static_view:
                self._static_planes = planes
        top = centre @ planes[:, :3].T + half @ np.abs(planes[:, :3]).T + planes[:, 3]  # (n, 5)
        return np.flatnonzero((top < 0.0).any(axis=1)).tolist()

    def view(self) -> list[float]:
        if self._static_view is not None:
            return self._static_view
        assert self.robot is not None
        pos, quat = self.robot.hand_pose()
        eye = transform_point(pos, quat, np.array(self.spec.eye))
        target = transform_point(pos, quat, np.array(self.spec.target))
        up = quat_to_matrix(quat) @ np.array(self.spec.up)
        return self.sim.view_matrix(eye, target, up)

    def render(self) -> np.ndarray:
        """(height, width, 3) uint8."""
        view = self.view()
        if not self._cull_links:
            return self.sim.render(self.width, self.height, view, self.proj, TABLE_RGB)
        hidden = self._outside(view)
        body = self.robot.body
        for i in hidden:
            self.sim.set_link_color(body, self._cull_links[i], (*self._colors[i][:3], 0.0))
        try:
            return self.sim.render(self.width, self.height, view, self.proj, TABLE_RGB)
        finally:
            for i in hidden:
                self.sim.set_link_color(body, self._cull_links[i], self._colors[i])


_N_TAXELS = names.TAXEL_ROWS * names.TAXEL_COLS
_CENTERS = np.stack(
    np.meshgrid(np.arange(names.TAXEL_COLS) + 0.5, np.arange(names.TAXEL_ROWS) + 0.5, indexing="xy"), axis=-1
)  # (rows, cols, 2) taxel centres as (u, v)


def _spread(uv: np.ndarray, force: np.ndarray) -> np.ndarray:
    """(rows, cols) taxel forces from contact points at ``uv`` (n, 2) with normal forces (n,).

    A box-on-pad contact is reported as the corners of the overlap patch only, so the force is spread
    over the taxels inside the points' bounding box (grown by half a taxel), each weighted by inverse
    distance to the points (a pressure gradient between unequal corners); the total is preserved.
    """
    lo = np.floor(uv.min(axis=0) - 0.5)
    hi = np.ceil(uv.max(axis=0) + 0.5)
    inside = np.all((_CENTERS >= lo) & (_CENTERS <= hi), axis=-1)
    d = np.linalg.norm(_CENTERS[:, :, None, :] - uv[None, None, :, :], axis=-1)  # (rows, cols, n)
    w = 1.0 / (d + 0.25) ** 2
    p = (w * force).sum(-1) / w.sum(-1) * inside
    total = p.sum()
    if total <= 0.0:
        grid = np.zeros(_CENTERS.shape[:2])
        for (u, v), f in zip(uv, force, strict=True):
            grid[int(v), int(u)] += f
        return grid
    return p * (force.sum() / total)


class Tactile:
    """Taxel grids on the two finger pads (layout in names.TACTILE_* and the module docstring)."""

    def __init__(self, sim: BulletSim, robot: PandaRobot) -> None:
        self.sim, self.robot = sim, robot
        self.z_lo = FINGER_LEN - PAD_LEN

    def pad(self, link: int, contacts: list[Contact] | None = None) -> np.ndarray:
        """(TACTILE_PER_PAD,) float32 for one finger link; ``contacts``: that link's contact points
        if already queried this step (else they are queried)."""
        out = np.zeros(names.TACTILE_PER_PAD, dtype=np.float64)
        if contacts is None:
            contacts = self.sim.contacts(self.robot.body, link_a=link)
        contacts = [c for c in contacts if c.normal_force > 0.0]
        if not contacts:
            return out.astype(np.float32)
        pos, quat = self.robot.finger_pose(link)
        rot = quat_to_matrix(quat)
        pos = np.asarray(pos)
        uv = np.empty((len(contacts), 2))
        force = np.empty(len(contacts))
        shear = np.zeros(3)
        for i, c in enumerate(contacts):
            local = (c.pos_on_a - pos) @ rot  # geometry.inverse_transform_point, rot computed once
            # Pad coordinates in taxel units: column across the pad, row from the tip.
            uv[i] = (
                (local[0] + PAD_HALF_X) / (2 * PAD_HALF_X) * names.TAXEL_COLS,
                (FINGER_LEN - local[2]) / PAD_LEN * names.TAXEL_ROWS,
            )
            force[i] = c.normal_force
            # Checked against a held leg: the reported friction sums to the part's weight pulling
            # the pads down, so it is the force on the pad (body A).
            shear += rot.T @ c.friction
        uv = np.clip(uv, 0.0, [names.TAXEL_COLS - 1e-6, names.TAXEL_ROWS - 1e-6])
        out[:_N_TAXELS] = _spread(uv, force).ravel()
        out[_N_TAXELS] = force.sum()
        out[_N_TAXELS + 1] = shear[0]
        out[_N_TAXELS + 2] = shear[2]
        return out.astype(np.float32)

    def read(self, contacts: dict[int, list[Contact]] | None = None) -> np.ndarray:
        """(TACTILE_DIM,) float32: left pad then right pad. ``contacts``: per finger link, its contact
        points already queried this step (the env shares one query with its task checks)."""
        contacts = contacts or {}
        return np.concatenate(
            [
                self.pad(LEFT_FINGER, contacts.get(LEFT_FINGER)),
                self.pad(RIGHT_FINGER, contacts.get(RIGHT_FINGER)),
            ]
        )
