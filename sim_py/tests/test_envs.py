"""The two-camera env variants: cameras, shapes, the visible goal, seeding, determinism."""

import numpy as np
import pytest

import slotscope_sim
from slotscope_sim import envs


def project(cam: dict, p: np.ndarray) -> np.ndarray:
    c = cam["extrinsics"] @ np.append(p, 1.0)
    uvw = cam["intrinsics"] @ c
    return uvw[:2] / uvw[2]


def names_with_class(session, cls: str) -> set:
    return {i for i, (_, c) in session.segmentation.items() if c == cls}


@pytest.mark.parametrize("fixture", ["pick", "stack"])
def test_two_cameras_with_shapes(fixture, request):
    s = request.getfixturevalue(fixture)
    o = s.reset(10000)
    assert list(o["cameras"]) == ["base_camera", "side_camera"]
    for cam in o["cameras"].values():
        assert cam["rgb"].shape == (128, 128, 3) and cam["rgb"].dtype == np.uint8
        assert cam["rgb"].flags.c_contiguous
        assert cam["segmentation"].shape == (128, 128) and cam["segmentation"].dtype == np.uint16
        assert cam["intrinsics"].shape == (3, 3) and cam["extrinsics"].shape == (3, 4)
        # fov π/2 at 128²: fx = fy = 64, principal point at the centre.
        np.testing.assert_allclose(np.diag(cam["intrinsics"])[:2], [64.0, 64.0], rtol=1e-5)
        np.testing.assert_allclose(cam["intrinsics"][:2, 2], [64.0, 64.0], rtol=1e-5)
    assert o["qpos"].shape == (9,) and o["tcp_pose"].shape == (7,) and o["goal"].shape == (3,)
    assert o["elapsed_steps"] == 0 and not o["success"]


def test_default_resolution_is_224():
    s = slotscope_sim.Session("PickCube-v1")
    try:
        cam = s.reset(3)["cameras"]["side_camera"]
        assert cam["rgb"].shape == (224, 224, 3)
    finally:
        s.close()


def test_pick_goal_marker_visible_where_projected(pick):
    goal_ids = names_with_class(pick, "goal")
    assert len(goal_ids) == 1
    for seed in (10000, 10001, 10002):
        o = pick.reset(seed)
        for name, cam in o["cameras"].items():
            ys, xs = np.nonzero(np.isin(cam["segmentation"], list(goal_ids)))
            if len(xs) < 5:
                continue  # occluded by the arm from this view
            centroid = np.array([xs.mean() + 0.5, ys.mean() + 0.5])
            err = np.linalg.norm(project(cam, o["goal"]) - centroid)
            assert err < 3.0, (seed, name, err)
    # Across seeds the marker must show up in at least one image.
    seen = sum(
        np.isin(c["segmentation"], list(goal_ids)).sum()
        for seed in (10000, 10001, 10002)
        for c in pick.reset(seed)["cameras"].values()
    )
    assert seen > 0


def test_hide_goal_flag_matches_stock_maniskill():
    s = slotscope_sim.Session("PickCube-v1", resolution=128, show_goal=False)
    try:
        goal_ids = list(names_with_class(s, "goal"))
        o = s.reset(10000)
        for cam in o["cameras"].values():
            assert not np.isin(cam["segmentation"], goal_ids).any()
    finally:
        s.close()


def test_cube_visible_in_both_cameras(pick, stack):
    for s, cls in ((pick, "cube"), (stack, "cube"), (stack, "target")):
        ids = list(names_with_class(s, cls))
        o = s.reset(10000)
        for name, cam in o["cameras"].items():
            assert np.isin(cam["segmentation"], ids).sum() > 5, (s.env_id, cls, name)


def test_stack_goal_is_cube_b_plus_4cm(stack):
    o = stack.reset(10000)
    b = stack.base.cubeB.pose.p[0].numpy()
    np.testing.assert_allclose(o["goal"], b + [0, 0, 0.04], atol=1e-6)
    assert stack.base.robot_uids == "panda"


def test_seeds_differ_and_repeat(pick):
    a = pick.reset(10000)
    b = pick.reset(10001)
    c = pick.reset(10000)
    assert not np.allclose(a["goal"], b["goal"])
    np.testing.assert_array_equal(a["goal"], c["goal"])
    np.testing.assert_array_equal(a["cameras"]["base_camera"]["rgb"], c["cameras"]["base_camera"]["rgb"])


def test_same_seed_same_actions_same_observations(pick):
    actions, ok = slotscope_sim.plan_expert("PickCube-v1", 10003)
    assert ok and len(actions) > 10

    def run():
        obs = [pick.reset(10003)]
        obs += [pick.step(a) for a in actions[:25]]
        return obs, pick.state()

    first, s1 = run()
    slotscope_sim.plan_expert("PickCube-v1", 10004)  # unrelated work in between
    pick.reset(10005)
    second, s2 = run()
    np.testing.assert_array_equal(s1, s2)
    for x, y in zip(first, second):
        for cam in x["cameras"]:
            np.testing.assert_array_equal(x["cameras"][cam]["rgb"], y["cameras"][cam]["rgb"])
            np.testing.assert_array_equal(x["cameras"][cam]["segmentation"], y["cameras"][cam]["segmentation"])
        np.testing.assert_array_equal(x["qpos"], y["qpos"])


def test_expert_succeeds_when_replayed(pick):
    actions, ok = slotscope_sim.plan_expert("PickCube-v1", 10000)
    assert ok and actions.shape[1] == 8 and actions.dtype == np.float32
    pick.reset(10000)
    grasped = False
    for a in actions:
        o = pick.step(a)
        grasped |= o["is_grasped"]
    assert grasped and o["success"] and o["elapsed_steps"] == len(actions)


def test_unknown_env_id_lists_valid_ids():
    with pytest.raises(ValueError, match="PickCube-v1, StackCube-v1"):
        slotscope_sim.Session("PushCube-v1")



@pytest.mark.parametrize("fixture", ["pick", "stack"])
def test_unrendered_steps_keep_poses_and_camera_models(fixture, request):
    s = request.getfixturevalue(fixture)
    rendered = s.reset(10000)
    before = s.renders
    s.set_render(False)
    try:
        o = s.reset(10000)
        assert s.renders == before, "an unrendered reset captured the cameras"
        for name, cam in o["cameras"].items():
            assert cam["rgb"].size == 0 and cam["segmentation"].size == 0
            np.testing.assert_array_equal(cam["intrinsics"], rendered["cameras"][name]["intrinsics"])
            np.testing.assert_array_equal(cam["extrinsics"], rendered["cameras"][name]["extrinsics"])
        n = 2 if fixture == "stack" else 1
        assert o["objects"].shape == (n, 7) and o["objects"].dtype == np.float32
        np.testing.assert_array_equal(o["objects"], rendered["objects"])
        # The cube(s) rest on the table: z = half the 4 cm edge, unit quaternions.
        np.testing.assert_allclose(o["objects"][:, 2], 0.02, atol=2e-3)
        np.testing.assert_allclose(np.linalg.norm(o["objects"][:, 3:], axis=1), 1.0, atol=1e-5)
        s.step(np.zeros(8, np.float32))
        assert s.renders == before
    finally:
        s.set_render(True)
    s.step(np.zeros(8, np.float32))
    assert s.renders == before + 1
