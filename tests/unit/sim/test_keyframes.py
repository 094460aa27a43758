"""The keyframe heuristic (sim/keyframes.py) on a synthetic sequence."""

from sim.keyframes import discover_keyframes


def test_keyframe_heuristic_on_a_synthetic_sequence():
    moving, still = [0.5] * 7, [0.0] * 7
    velocities = [moving] * 5 + [still] + [moving] * 5 + [still] * 2 + [moving] * 4 + [still]
    gripper = [1.0] * 11 + [0.0] * 7
    keyframes = discover_keyframes(gripper, velocities)
    assert 5 in keyframes  # the arm stopped
    assert 11 in keyframes  # the gripper closed
    assert keyframes[-1] == len(gripper) - 1
    assert 12 not in keyframes  # the stop right after the gripper change is not a second keyframe
    # the arm still from before a gripper change until after the stop buffer: one keyframe, the change
    velocities = [moving] * 5 + [still] * 8 + [moving] * 4 + [still]
    gripper = [1.0] * 6 + [0.0] * 12
    assert discover_keyframes(gripper, velocities) == [6, 17]
