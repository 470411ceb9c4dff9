"""URDF robots through pytorch-kinematics against the closed-form tunnel walker."""

import math

import numpy as np
import pytest
import torch

import torchclf as tc
from torchclf.models.systems import Scene, URDFRobot, walker, walker_urdf

# pytorch-kinematics parses URDF offsets in float32: ~1e-8 relative error on non-representable offsets.
FLOAT32_OFFSETS = 1e-6


def states(rng, shape=(4, 5)):
    """Random states [*shape, 2] inside the tunnel: x in [-11, 11] cm, phi in [-0.5, 0.5] rad."""
    return torch.as_tensor(np.stack([rng.uniform(-11, 11, size=shape), rng.uniform(-0.5, 0.5, size=shape)], -1))


def test_sensor_at_the_centre_equals_the_closed_form(rng):
    urdf, closed = tc.systems.tunnel(robot="urdf"), tc.systems.tunnel()
    x = states(rng)
    assert urdf.measure(x, 0).shape == (4, 5, 1)
    torch.testing.assert_close(urdf.measure(x, 0), closed.measure(x, 0), rtol=0, atol=FLOAT32_OFFSETS)


def test_offset_sensor_follows_the_rotation(rng):
    offset = (0.3, 2.0)  # 0.3 is not a float32 number: this exercises the documented tolerance
    robot = walker(sensor_offset=offset)
    x = states(rng, (7,))
    lateral = x[:, 0] + offset[0] * torch.cos(x[:, 1]) + offset[1] * torch.sin(x[:, 1])
    torch.testing.assert_close(robot.measure(x, 0)[:, 0], 17.0 - lateral.abs(), rtol=0, atol=FLOAT32_OFFSETS)


@pytest.mark.parametrize("pose, safe", [
    ((0.0, 0.0), True),      # straight, at the centre
    ((12.0, 0.0), True),     # straight, the footprint touches the wall: the paper's limit
    ((12.01, 0.0), False),   # straight, just past it
    ((-12.01, 0.0), False),
    ((11.0, 0.4), False),    # centre inside 12 cm, but rotated: a front leg is through the wall
    ((-11.0, -0.4), False),
    ((-11.0, 0.4), False),   # the rear leg on the other side
    ((10.0, 0.3), True),     # rotated, yet clear
])
def test_footprint_safety_on_hand_made_poses(pose, safe):
    robot = walker()
    assert robot.is_safe(torch.tensor([pose], dtype=torch.float64)).tolist() == [safe]
    centre_based = tc.systems.tunnel().safe(torch.tensor([pose], dtype=torch.float64), 0).item()
    if abs(pose[1]) < 1e-12:
        assert centre_based == safe  # without rotation both checks agree


def test_gradients_match_and_second_derivatives_work(rng):
    robot = walker(sensor_offset=(1.0, 2.0))
    x = torch.tensor([[3.0, 0.2], [-4.0, -0.1]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda s: robot.measure(s, 0), (x,))
    closed = lambda s: 17.0 - (s[:, 0] + torch.cos(s[:, 1]) + 2.0 * torch.sin(s[:, 1])).abs()  # noqa: E731
    (grad,) = torch.autograd.grad(robot.measure(x, 0).sum(), x, create_graph=True)
    (grad_closed,) = torch.autograd.grad(closed(x).sum(), x, create_graph=True)
    torch.testing.assert_close(grad, grad_closed, rtol=0, atol=FLOAT32_OFFSETS)
    (second,) = torch.autograd.grad(grad[:, 1].sum(), x)  # needs analytical_grad=False inside
    (second_closed,) = torch.autograd.grad(grad_closed[:, 1].sum(), x)
    torch.testing.assert_close(second, second_closed, rtol=0, atol=FLOAT32_OFFSETS)


def test_dtype_device_and_batch_shapes():
    robot = walker(dtype=torch.float32)
    x = torch.zeros(2, 3, 2, dtype=torch.float32)
    assert robot.measure(x, 0).dtype == torch.float32 and robot.measure(x, 0).shape == (2, 3, 1)
    assert robot.is_safe(x).shape == (2, 3)


def test_scene_segments():
    scene = Scene(starts=[[0.0, 0.0]], ends=[[4.0, 0.0]])  # free side: y > 0
    points = torch.tensor([[2.0, 3.0], [7.0, 4.0], [2.0, -1.0], [7.0, -1.0]], dtype=torch.float64)
    torch.testing.assert_close(scene.distance(points), torch.tensor([3.0, 5.0, 1.0, math.hypot(3, 1)], dtype=torch.float64))
    assert scene.crossed(points).tolist() == [False, False, True, False]  # beyond the span is not crossing
    with pytest.raises(ValueError, match="zero length"):
        Scene(starts=[[1.0, 1.0]], ends=[[1.0, 1.0]])
    with pytest.raises(ValueError, match=r"\[W, 2\]"):
        Scene(starts=[[1.0, 1.0, 0.0]], ends=[[1.0, 2.0, 0.0]])


def test_bad_links_and_joints_are_named():
    with pytest.raises(ValueError, match="link 'lidar' is not in the URDF"):
        URDFRobot(walker_urdf(), joints=("lateral", "yaw"), sensor_link="lidar", footprint_links=("leg_front_left",),
                  scene=Scene.tunnel())
    with pytest.raises(ValueError, match="must name every movable joint"):
        URDFRobot(walker_urdf(), joints=("lateral",), sensor_link="sensor", footprint_links=("leg_front_left",),
                  scene=Scene.tunnel())
    with pytest.raises(ValueError, match="robot must be"):
        tc.systems.tunnel(robot="lidar")


def test_importing_torchclf_does_not_import_pytorch_kinematics():
    import subprocess
    import sys
    code = "import sys, torchclf; torchclf.models.systems.tunnel(); print('pytorch_kinematics' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"
