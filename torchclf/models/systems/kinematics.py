"""Robots from URDF through pytorch-kinematics: sensor pose and body footprint in a planar scene.

``URDFRobot`` turns a URDF (file or string), the names of the joints that form
the state, a sensor link and footprint links into two batched, differentiable
functions for a ``System``:

* ``measure(x, k)``: the distance from the sensor link's origin to the nearest
  wall of a ``Scene`` (walls are line segments in the plane);
* ``is_safe(x)``: False where any footprint point has crossed a wall, so the
  robot's rotation counts, not only its centre.

Notes on pytorch-kinematics (imported lazily, on first use):

* It accepts joint values [B, n_joints] only, so leading dimensions are flattened.
* It parses URDF offsets into float32 before ``.to(float64)``; offsets that are
  not exactly representable (0.3 cm, say) carry a relative error of ~1e-8.
  Tests compare against closed forms with a tolerance that reflects this.
* Its default analytical backward does not support higher-order derivatives;
  ``analytical_grad=False`` makes it plain autograd, which is what the belief
  tree's backward pass (and anything differentiating twice) needs.
"""

from __future__ import annotations

import xml.etree.ElementTree as ElementTree
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import torch
from torch import Tensor

WALKER_LINKS = dict(joints=("lateral", "yaw"), sensor_link="sensor",
                    footprint_links=tuple(f"leg_{a}_{b}" for b in ("left", "right") for a in ("front", "middle", "rear")))


def walker_urdf(sensor_offset: tuple[float, float] = (0.0, 0.0)) -> str:
    """The packaged walker URDF with its sensor mounted at ``sensor_offset`` (body frame, cm)."""
    text = resources.files("torchclf.models.systems.robots").joinpath("walker.urdf").read_text()
    if tuple(sensor_offset) == (0.0, 0.0):
        return text
    root = ElementTree.fromstring(text)
    mount = next(j for j in root.iter("joint") if j.get("name") == "sensor_mount")
    mount.find("origin").set("xyz", f"{float(sensor_offset[0])!r} {float(sensor_offset[1])!r} 0")
    return ElementTree.tostring(root, encoding="unicode")


@dataclass(frozen=True, eq=False)
class Scene:
    """Walls as directed line segments in the plane (X lateral, Y along the path, the robot at Y = 0).

    The free side of a segment from ``start`` to ``end`` is on its left.
    """

    starts: Tensor
    """[W, 2] segment start points."""
    ends: Tensor
    """[W, 2] segment end points."""

    def __post_init__(self) -> None:
        starts, ends = torch.as_tensor(self.starts, dtype=torch.float64), torch.as_tensor(self.ends, dtype=torch.float64)
        if starts.ndim != 2 or starts.shape[-1] != 2 or starts.shape != ends.shape:
            raise ValueError(f"Scene: starts and ends must both be [W, 2], got {tuple(starts.shape)} and {tuple(ends.shape)}")
        if ((ends - starts).norm(dim=-1) == 0).any():
            raise ValueError("Scene: a wall segment has zero length")
        object.__setattr__(self, "starts", starts)
        object.__setattr__(self, "ends", ends)

    @classmethod
    def tunnel(cls, wall: float = 17.0, length: float = 1e4) -> "Scene":
        """Two walls at X = +-wall, free space between them."""
        return cls(starts=[[wall, -length], [-wall, length]], ends=[[wall, length], [-wall, -length]])

    def _geometry(self, points: Tensor):
        """Signed distance [..., W] (positive on the free side) and distance to the segment [..., W]."""
        a = self.starts.to(points)
        direction = self.ends.to(points) - a
        length = direction.norm(dim=-1)
        relative = points.unsqueeze(-2) - a  # [..., W, 2]
        along = (relative * direction).sum(-1) / length**2
        signed = (direction[:, 0] * relative[..., 1] - direction[:, 1] * relative[..., 0]) / length
        closest = a + along.clamp(0.0, 1.0).unsqueeze(-1) * direction
        return signed, along, (points.unsqueeze(-2) - closest).norm(dim=-1)

    def distance(self, points: Tensor) -> Tensor:
        """points [..., 2] -> distance to the nearest wall [...]."""
        return self._geometry(points)[2].amin(-1)

    def crossed(self, points: Tensor) -> Tensor:
        """points [..., 2] -> [...] True where a point lies beyond a wall (on its far side, within its span)."""
        signed, along, _ = self._geometry(points)
        return ((signed < 0) & (along >= 0) & (along <= 1)).any(-1)


class URDFRobot:
    """A URDF robot whose joint values are the state (in the order of ``joints``)."""

    def __init__(self, urdf: str | Path, joints: tuple[str, ...], sensor_link: str, footprint_links: tuple[str, ...],
                 scene: Scene, dtype: torch.dtype = torch.float64, device=None):
        import pytorch_kinematics as pk  # heavy: only when a URDF robot is built

        text = Path(urdf).read_text() if isinstance(urdf, Path) or not str(urdf).lstrip().startswith("<") else str(urdf)
        self.chain = pk.build_chain_from_urdf(text).to(dtype=dtype, device=device)
        names = self.chain.get_joint_parameter_names()
        missing = [j for j in joints if j not in names]
        if missing or len(joints) != len(names):
            raise ValueError(f"URDFRobot: joints {list(joints)} must name every movable joint of the URDF {names}")
        self.order = torch.tensor([list(joints).index(name) for name in names], device=device)  # chain order <- state
        frames = self.chain.get_frame_names(exclude_fixed=False)
        for link in (sensor_link, *footprint_links):
            if link not in frames:
                raise ValueError(f"URDFRobot: link {link!r} is not in the URDF (links: {frames})")
        self.sensor_index = self.chain.get_frame_indices(sensor_link)
        self.footprint_index = self.chain.get_frame_indices(*footprint_links)
        self.scene = scene
        self.state_dim = len(joints)

    def positions(self, x: Tensor, frames: Tensor) -> Tensor:
        """x: [..., n] joint values -> planar (X, Y) positions [..., F, 2] of the given frame indices."""
        batch = x.shape[:-1]
        joint_values = x.reshape(-1, self.state_dim)[:, self.order]  # pytorch-kinematics takes [B, n_joints]
        transforms = self.chain.forward_kinematics_tensor(joint_values, analytical_grad=False)  # [frames, B, 4, 4]
        planar = transforms[frames.to(transforms.device)][..., :2, 3]  # [F, B, 2]
        return planar.transpose(0, 1).reshape(*batch, len(frames), 2)

    def measure(self, x: Tensor, k: int) -> Tensor:
        """Distance from the sensor to the nearest wall: x [..., n] -> [..., 1]."""
        return self.scene.distance(self.positions(x, self.sensor_index))

    def is_safe(self, x: Tensor) -> Tensor:
        """x [..., n] -> [...] True unless a footprint point has crossed a wall."""
        return ~self.scene.crossed(self.positions(x, self.footprint_index)).any(-1)


def walker(wall: float = 17.0, sensor_offset: tuple[float, float] = (0.0, 0.0), dtype: torch.dtype = torch.float64,
           device=None) -> URDFRobot:
    """The packaged six-legged walker in the paper's tunnel."""
    return URDFRobot(walker_urdf(sensor_offset), scene=Scene.tunnel(wall), dtype=dtype, device=device, **WALKER_LINKS)
