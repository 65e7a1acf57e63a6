import math

import cv2
import numpy as np
import pytest

from a2pm.errors import InputError
from a2pm.geometry import (check_intrinsics, estimate_fundamental, estimate_homography,
                           estimate_pose, fundamental_from_pose, pose_at_size, pose_auc,
                           pose_error_deg, rotation_error_deg, sampson_distance,
                           scale_intrinsics, scale_points, symmetric_epipolar_distance,
                           translation_error_deg)

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])


def rotation(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = math.radians(deg)
    S = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * S + (1 - math.cos(a)) * S @ S


def synthetic_scene(R, t, n=300, seed=0):
    rng = np.random.default_rng(seed)
    X0 = np.column_stack([rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(4, 12, n)])
    X1 = X0 @ R.T + t
    p0 = (X0 @ K.T)[:, :2] / X0[:, 2:]
    p1 = (X1 @ K.T)[:, :2] / X1[:, 2:]
    return p0, p1


@pytest.mark.parametrize("axis,deg,t", [((0, 1, 0), 10, (1, 0, 0.2)), ((1, 1, 0), 4, (0.1, -0.3, 1)),
                                        ((0.2, 1, 0.1), 25, (-1, 0.1, 0.3))])
def test_pose_recovered_noise_free(axis, deg, t):
    R = rotation(axis, deg)
    t = np.asarray(t, float)
    p0, p1 = synthetic_scene(R, t)
    pose = estimate_pose(p0, p1, K, K)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    err_R, err_t = pose_error_deg(pose, T)
    assert err_R < 0.1 and err_t < 0.1
    assert pose.n_inliers > 0.95 * len(p0)
    assert np.isclose(np.linalg.norm(pose.t), 1.0)
    # sign convention: X1 = R X0 + t, the direction itself (not only up to sign)
    assert pose.t @ (t / np.linalg.norm(t)) > 0.999


def test_pose_with_outliers_and_noise():
    R, t = rotation((0, 1, 0), 8), np.array([1.0, 0.1, 0.1])
    p0, p1 = synthetic_scene(R, t, n=400, seed=1)
    rng = np.random.default_rng(2)
    p1 = p1 + rng.normal(0, 0.3, p1.shape)
    p1[:100] = rng.uniform(0, 640, (100, 2))  # 25% outliers
    pose = estimate_pose(p0, p1, K, K)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    assert max(pose_error_deg(pose, T)) < 2.0
    assert pose.inliers[:100].mean() < 0.2


def test_pose_too_few_matches_is_none_and_error_infinite():
    p = np.random.default_rng(0).uniform(0, 600, (4, 2))
    pose = estimate_pose(p, p + 1, K, K)
    assert pose is None
    assert pose_error_deg(None, np.eye(4)) == (math.inf, math.inf)


@pytest.mark.parametrize("bad", [np.eye(2), np.zeros((3, 3)), [[1, 0, 0], [0, float("nan"), 0], [0, 0, 1]],
                                 "abc"])
def test_check_intrinsics_rejects(bad):
    with pytest.raises(InputError) as exc:
        check_intrinsics(bad, "K0")
    assert exc.value.field == "K0"


def test_translation_error_is_sign_free_and_rotation_error():
    assert translation_error_deg([1, 0, 0], [-1, 0, 0]) == pytest.approx(0.0, abs=1e-6)
    assert translation_error_deg([1, 0, 0], [0, 1, 0]) == pytest.approx(90.0)
    assert translation_error_deg([1, 0, 0], [1, 1, 0]) == pytest.approx(45.0)
    assert translation_error_deg([1, 0, 0], [-1, 1, 0]) == pytest.approx(45.0)
    assert rotation_error_deg(rotation((0, 0, 1), 30), np.eye(3)) == pytest.approx(30.0)


def test_pose_auc_by_hand():
    # errors 1, 3, inf. Up to 5: (1/6 + 1 + 4/3) / 5 = 0.5; up to 2: (1/6 + 1/3) / 2 = 0.25
    assert pose_auc([3.0, math.inf, 1.0], (5, 2)) == pytest.approx([0.5, 0.25])
    assert pose_auc([0.0, 0.0], (5,)) == pytest.approx([1.0])
    assert pose_auc([math.inf], (5,)) == pytest.approx([0.0])
    # a single error e below t: area = (t - e) / t + e / 2t
    assert pose_auc([2.0], (10,)) == pytest.approx([(8 + 1) / 10])


def test_sampson_and_epipolar_distance_zero_on_true_matches_and_positive_off():
    R, t = rotation((0, 1, 0), 10), np.array([1.0, 0, 0.2])
    p0, p1 = synthetic_scene(R, t, n=50)
    F = fundamental_from_pose(R, t, K, K)
    assert sampson_distance(F, p0, p1).max() < 1e-6
    assert symmetric_epipolar_distance(F, p0, p1).max() < 1e-6
    shifted = p1 + np.array([0.0, 3.0])
    assert sampson_distance(F, p0, shifted).mean() > 0.5
    # the epipolar lines run nearly along x (t along x): a 3 px shift in y is ~3 px off in both images
    d = symmetric_epipolar_distance(F, p0, shifted)
    assert np.all(d > 2.5) and np.all(d < 3.5)


def test_fundamental_and_homography_estimation():
    R, t = rotation((0, 1, 0), 10), np.array([1.0, 0, 0.2])
    p0, p1 = synthetic_scene(R, t, n=200)
    F, inl = estimate_fundamental(p0, p1)
    assert inl.mean() > 0.95
    assert sampson_distance(F, p0, p1).max() < 0.5
    H_true = np.array([[1.1, 0.05, 10], [-0.03, 0.95, 5], [1e-4, 2e-5, 1.0]])
    q0 = np.random.default_rng(3).uniform(0, 600, (100, 2))
    q1h = np.column_stack([q0, np.ones(100)]) @ H_true.T
    q1 = q1h[:, :2] / q1h[:, 2:]
    H, inl = estimate_homography(q0, q1)
    assert np.allclose(H / H[2, 2], H_true, atol=1e-3)
    assert estimate_homography(q0[:3], q1[:3]) == (None, None)


def test_scale_intrinsics_matches_resize_of_pixel_centres():
    Ks = scale_intrinsics(K, (0.5, 0.25))
    # the centre of pixel (0, 0) is at the corner-aligned (0.5, 0.5): after x0.5 it lies at 0.25 - 0.5
    X = np.array([0.3, -0.2, 2.0])
    u = (K @ X)[:2] / X[2]
    us = (Ks @ X)[:2] / X[2]
    assert np.allclose(us, (u + 0.5) * np.array([0.5, 0.25]) - 0.5)
    assert np.allclose(scale_points(u[None], (0.5, 0.25))[0], us)


def test_pose_at_size_is_the_pose_of_the_resized_images():
    """The matches and K of 1280 x 960 images brought to 640 give the scene's pose, the same
    as estimate_pose on the points and K of the images resized by half."""
    R, t = rotation([0, 1, 0.2], 12), np.array([1.0, 0.1, 0.2])
    p0, p1 = synthetic_scene(R, t)  # K's pixels: 640 x 480 images
    big0, big1 = scale_points(p0, (2, 2)), scale_points(p1, (2, 2))
    K_big = scale_intrinsics(K, (2, 2))
    pose = pose_at_size(big0, big1, (960, 1280), (960, 1280), K_big, K_big, 640)
    assert pose is not None
    assert rotation_error_deg(pose.R, R) < 0.05 and translation_error_deg(pose.t, t) < 0.1
    direct = estimate_pose(p0, p1, K, K)
    assert rotation_error_deg(pose.R, direct.R) < 0.05


def test_a_usac_assertion_falls_back_to_ransac(monkeypatch):
    """OpenCV's USAC asserts (``!model.empty()``) on some near-degenerate real match sets
    (the MESA area of middlebury_ArtL, see test_mesa); that failure cannot be built
    synthetically, so MAGSAC is made to raise here and the fallback must answer."""
    import a2pm.geometry as geometry

    real = geometry.cv2.findFundamentalMat

    def magsac_fails(p0, p1, method, *args):
        if method == cv2.USAC_MAGSAC:
            raise cv2.error("(-215:Assertion failed) !model.empty() in function 'setModelParameters'")
        return real(p0, p1, method, *args)

    rng = np.random.default_rng(3)
    X = np.c_[rng.uniform(-2, 2, (200, 2)), rng.uniform(4, 8, 200)]
    p0 = X[:, :2] / X[:, 2:] * 500 + 320
    Y = X + [0.5, 0.1, 0.2]
    p1 = Y[:, :2] / Y[:, 2:] * 500 + 320
    monkeypatch.setattr(geometry.cv2, "findFundamentalMat", magsac_fails)
    F, mask = geometry.estimate_fundamental(p0, p1)
    assert F is not None and mask.sum() > 180
    assert np.median(geometry.sampson_distance(F, p0, p1)) < 0.1

    def always_fails(*args, **kwargs):
        raise cv2.error("no model")

    monkeypatch.setattr(geometry.cv2, "findFundamentalMat", always_fails)
    assert geometry.estimate_fundamental(p0, p1) == (None, None)


@pytest.mark.parametrize("estimator", ["opencv", "poselib"])
def test_both_estimators_recover_pose_f_and_h_through_outliers(estimator):
    R, t = rotation((0, 1, 0), 8), np.array([1.0, 0.1, 0.1])
    p0, p1 = synthetic_scene(R, t, n=400, seed=1)
    rng = np.random.default_rng(2)
    p1 = p1 + rng.normal(0, 0.3, p1.shape)
    p1[:100] = rng.uniform(0, 640, (100, 2))  # 25% outliers
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    pose = estimate_pose(p0, p1, K, K, estimator=estimator)
    assert max(pose_error_deg(pose, T)) < 2.0
    assert pose.inliers[:100].mean() < 0.2 and pose.inliers[100:].mean() > 0.8
    assert np.isclose(np.linalg.norm(pose.t), 1.0) and pose.t @ (t / np.linalg.norm(t)) > 0.99
    F, inl = estimate_fundamental(p0, p1, estimator=estimator)
    assert inl[:100].mean() < 0.2 and inl[100:].mean() > 0.8
    assert np.median(sampson_distance(F, p0[100:], p1[100:])) < 1.0
    H_true = np.array([[1.1, 0.05, 10], [-0.03, 0.95, 5], [1e-4, 2e-5, 1.0]])
    q0 = np.random.default_rng(3).uniform(0, 600, (100, 2))
    q1h = np.column_stack([q0, np.ones(100)]) @ H_true.T
    H, _ = estimate_homography(q0, q1h[:, :2] / q1h[:, 2:], estimator=estimator)
    assert np.allclose(H / H[2, 2], H_true, atol=1e-3)
    assert estimate_pose(p0[:4], p1[:4], K, K, estimator=estimator) is None


def test_estimator_settings_are_checked():
    from a2pm.errors import ConfigError
    p0, p1 = synthetic_scene(rotation((0, 1, 0), 8), np.array([1.0, 0, 0]))
    with pytest.raises(ConfigError) as e:
        estimate_pose(p0, p1, K, K, estimator="ransac")
    assert e.value.field == "estimator" and "opencv, poselib" in e.value.message
    for bad in (0, -1.0, float("nan"), True, "1"):
        with pytest.raises(ConfigError) as e:
            estimate_fundamental(p0, p1, bad, estimator="poselib")
        assert e.value.field == "estimator_threshold"
