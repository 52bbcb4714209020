"""RANSAC SE(2) alignment: recovery with >= 50 % outliers, the trial-count formula vs the
Hartley-Zisserman table and vs an empirical success rate over seeds."""

import math

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
from jaxtyping import TypeCheckError

from jaxslam import alignment

THRESH = 0.05  # inlier gate (m); the point noise below is sigma = 0.01 m per coordinate

# shape/type errors: our ValueError, or jaxtyping's when run with --jaxtyping-packages
BAD = (ValueError, TypeCheckError)


def _rot(th):
    return np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])


def _kabsch(src, tgt):
    """Independent oracle: least-squares SE(2) by SVD of the cross-covariance (Arun et al.)."""
    ms, mt = src.mean(0), tgt.mean(0)
    U, _, Vt = np.linalg.svd((src - ms).T @ (tgt - mt))
    R = Vt.T @ U.T
    if np.linalg.det(R) < 0:
        Vt[-1] *= -1
        R = Vt.T @ U.T
    t = mt - R @ ms
    return np.array([t[0], t[1], math.atan2(R[1, 0], R[0, 0])])


def _problem(seed, n_in=20, n_out=20, pose=(1.0, -2.0, 0.7)):
    rng = np.random.default_rng(seed)
    src_in = rng.uniform(-5, 5, (n_in, 2))
    tgt_in = src_in @ _rot(pose[2]).T + np.array(pose[:2]) + 0.01 * rng.normal(size=(n_in, 2))
    src = np.vstack([src_in, rng.uniform(-5, 5, (n_out, 2))])
    tgt = np.vstack([tgt_in, rng.uniform(-6, 6, (n_out, 2))])
    perm = rng.permutation(len(tgt))
    return src, tgt[perm], np.argsort(perm)[:n_in], np.array(pose), src_in, tgt_in


# Hartley & Zisserman, Multiple View Geometry, table 4.3 (p = 0.99): outlier fraction -> trials.
HZ = {
    2: {0.05: 2, 0.10: 3, 0.20: 5, 0.25: 6, 0.30: 7, 0.40: 11, 0.50: 17},
    4: {0.05: 3, 0.10: 5, 0.20: 9, 0.25: 13, 0.30: 17, 0.40: 34, 0.50: 72},
}


@pytest.mark.parametrize("s", [2, 4])
def test_trials_match_hartley_zisserman_table(s):
    for eps, k in HZ[s].items():
        assert alignment.ransac_trials(0.99, 1.0 - eps, s) == k


def test_trials_and_success_prob_are_inverse():
    for w in (0.1, 0.3, 0.5, 0.9):
        k = alignment.ransac_trials(0.95, w)
        assert alignment.ransac_success_prob(k, w) >= 0.95
        if k > 1:
            assert alignment.ransac_success_prob(k - 1, w) < 0.95
    assert alignment.ransac_trials(0.99, 1.0) == 1


def test_trials_bad_input():
    with pytest.raises(ValueError, match="success_prob"):
        alignment.ransac_trials(1.0, 0.5)
    with pytest.raises(ValueError, match="inlier_ratio"):
        alignment.ransac_trials(0.9, 0.0)
    with pytest.raises(ValueError, match="sample_size"):
        alignment.ransac_trials(0.9, 0.5, 0)


def test_recovers_transform_with_half_outliers_unknown_correspondence():
    """50 % outliers in both sets, order shuffled: the pose is within 2 cm / 0.3° of the truth and
    equals the least-squares fit of the true pairs (SVD oracle) once the inliers are found."""
    src, tgt, match, pose, src_in, tgt_in = _problem(0)
    sv = jnp.ones(len(src), bool)  # explicit mask: shares the compiled trace with the mask test
    res = alignment.ransac_align(
        src, tgt, key=jr.key(1), num_trials=2000, threshold=THRESH, source_valid=sv
    )
    est = np.asarray(res.pose)
    assert np.linalg.norm(est[:2] - pose[:2]) < 0.02
    assert abs(est[2] - pose[2]) < math.radians(0.3)
    inl = np.asarray(res.inliers)
    assert inl[:20].all() and not inl[20:].any()
    np.testing.assert_array_equal(np.asarray(res.matches)[:20], match)
    np.testing.assert_allclose(est, _kabsch(src_in, tgt_in), atol=1e-9)
    assert int(res.num_inliers) == 20 and float(res.rmse) < THRESH


def test_recovers_with_candidates_60_percent_wrong(getkey):
    rng = np.random.default_rng(3)
    n = 50
    # a jittered 10 x 5 grid (spacing 0.8 m): nearest neighbours are unambiguous at 5 cm
    gx, gy = np.meshgrid(np.arange(10), np.arange(5))
    src = 0.8 * np.stack([gx.ravel(), gy.ravel()], 1) + rng.uniform(-0.2, 0.2, (n, 2))
    pose = np.array([-0.5, 0.3, -2.5])
    tgt = src @ _rot(pose[2]).T + pose[:2] + 0.01 * rng.normal(size=(n, 2))
    wrong = rng.permutation(n)[:30]
    cand = np.stack([np.arange(n), np.arange(n)], 1)
    cand[wrong, 1] = (cand[wrong, 1] + rng.integers(1, n, 30)) % n
    k = alignment.ransac_trials(0.999, 0.4)
    res = alignment.ransac_align(
        src, tgt, key=getkey(), num_trials=k, threshold=THRESH, candidates=jnp.asarray(cand)
    )
    np.testing.assert_allclose(np.asarray(res.pose), _kabsch(src, tgt), atol=1e-9)
    assert int(res.num_inliers) == n


def test_empirical_success_rate_matches_formula():
    """Candidates with inlier ratio w, k = ransac_trials(0.9, 0.5) = 9 trials, 400 seeds.

    A run succeeds iff some trial draws 2 correct candidates (one wrong candidate gives a pose
    with a handful of inliers against all n for the right one). Trials draw 2 *distinct*
    candidates, so the exact per-trial probability is q = C(wn, 2) / C(n, 2) (slightly below
    w², the formula's with-replacement value) and the success rate is 1 − (1 − q)^k. The
    empirical rate must lie within 4 binomial standard deviations (a false alarm once in ~16 000
    runs) of that, and within 4σ + 0.01 of the formula's 1 − (1 − w²)^k. Measured (seed 0):
    w = 0.3: 0.53 (exact 0.54, formula 0.57); 0.5: 0.92 (0.92, 0.92); 0.7: 1.00 (0.996, 0.997).
    """
    n, seeds = 40, 400
    k = alignment.ransac_trials(0.9, 0.5)
    assert k == 9
    rng = np.random.default_rng(0)
    src = rng.uniform(-4, 4, (n, 2))
    pose = np.array([0.8, 0.1, 1.2])
    tgt = src @ _rot(pose[2]).T + pose[:2]

    @jax.jit
    def run_all(cand, keys):
        f = lambda key: (
            alignment.ransac_align(
                src, tgt, key=key, num_trials=k, threshold=THRESH, candidates=cand
            ).pose
        )
        return jax.vmap(f)(keys)

    for w in (0.3, 0.5, 0.7):
        n_good = round(w * n)
        cand = np.stack([np.arange(n), np.arange(n)], 1)
        cand[n_good:, 1] = (cand[n_good:, 1] + 1 + rng.integers(0, n - 1, n - n_good)) % n
        poses = np.asarray(run_all(jnp.asarray(cand), jr.split(jr.key(int(10 * w)), seeds)))
        ok = (np.linalg.norm(poses[:, :2] - pose[:2], axis=1) < 1e-6) & (
            np.abs(poses[:, 2] - pose[2]) < 1e-6
        )
        rate = ok.mean()
        q = n_good * (n_good - 1) / (n * (n - 1))
        exact = 1 - (1 - q) ** k
        formula = alignment.ransac_success_prob(k, n_good / n)
        sigma = math.sqrt(max(exact * (1 - exact), 1e-4) / seeds)
        assert abs(rate - exact) <= 4 * sigma, (w, rate, exact)
        assert abs(rate - formula) <= 4 * sigma + 0.01 + (formula - exact), (w, rate, formula)


def test_float32_and_vmap_over_problems(getkey):
    probs = [_problem(s, 12, 12) for s in (5, 6)]
    src = jnp.asarray(np.stack([p[0] for p in probs]), jnp.float32)
    tgt = jnp.asarray(np.stack([p[1] for p in probs]), jnp.float32)
    keys = jr.split(getkey(), 2)
    f = lambda s, t, k: alignment.ransac_align(s, t, key=k, num_trials=1000, threshold=THRESH)
    batch = jax.vmap(f)(src, tgt, keys)
    assert batch.pose.dtype == jnp.float32
    one = f(src[1], tgt[1], keys[1])
    np.testing.assert_allclose(np.asarray(batch.pose[1]), np.asarray(one.pose), atol=1e-5)
    for b in range(2):
        np.testing.assert_allclose(np.asarray(batch.pose[b]), probs[b][3], atol=0.03)


def test_masks_exclude_points(getkey):
    src, tgt, _, pose, _, _ = _problem(7)
    # Poison three source inliers with NaN and mask them out: the result must stay finite.
    src = src.copy()
    src[:3] = np.nan
    sv = np.ones(len(src), bool)
    sv[:3] = False
    res = alignment.ransac_align(
        src, tgt, key=getkey(), num_trials=2000, threshold=THRESH, source_valid=jnp.asarray(sv)
    )
    assert np.all(np.isfinite(np.asarray(res.pose)))
    np.testing.assert_allclose(np.asarray(res.pose), pose, atol=0.03)
    inl = np.asarray(res.inliers)
    assert not inl[:3].any() and inl[3:20].all()


def test_bad_input(getkey):
    src, tgt, *_ = _problem(0, 5, 0)
    with pytest.raises(BAD, match="source"):
        alignment.ransac_align(src[:, :1], tgt, key=getkey(), num_trials=4, threshold=0.1)
    with pytest.raises(BAD, match="threshold"):
        alignment.ransac_align(src, tgt, key=getkey(), num_trials=4, threshold=jnp.ones(2))
    with pytest.raises(BAD, match="num_trials"):
        alignment.ransac_align(src, tgt, key=getkey(), num_trials=0, threshold=0.1)
    with pytest.raises(BAD, match="source_valid"):
        alignment.ransac_align(
            src, tgt, key=getkey(), num_trials=4, threshold=0.1, source_valid=jnp.ones(5)
        )
    with pytest.raises(BAD, match="candidates"):
        alignment.ransac_align(
            src, tgt, key=getkey(), num_trials=4, threshold=0.1, candidates=jnp.zeros((3, 2))
        )
    # The run-time checks (inside the compiled function) use the shapes and static arguments of
    # the recovery tests above, so they reuse those compilations instead of compiling their own.
    src40, tgt40, *_ = _problem(0)
    with pytest.raises(Exception, match="threshold"):
        jax.block_until_ready(
            alignment.ransac_align(
                src40, tgt40, key=getkey(), num_trials=2000, threshold=-1.0,
                source_valid=jnp.ones(40, bool),
            )
        )  # fmt: skip
    with pytest.raises(Exception, match="source_valid must keep"):
        jax.block_until_ready(
            alignment.ransac_align(
                src40, tgt40, key=getkey(), num_trials=2000, threshold=0.1,
                source_valid=jnp.asarray(np.arange(40) < 1),
            )
        )  # fmt: skip
    cand = np.stack([np.arange(50), np.arange(50)], 1)
    cand[1, 1] = 99  # out of range for 50 target points
    with pytest.raises(Exception, match="out of range"):
        jax.block_until_ready(
            alignment.ransac_align(
                np.vstack([src40] * 2)[:50],
                np.vstack([tgt40] * 2)[:50], key=getkey(),
                num_trials=alignment.ransac_trials(0.999, 0.4), threshold=THRESH,
                candidates=jnp.asarray(cand),
            )
        )  # fmt: skip


def test_plot_alignment():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    src, tgt, *_ = _problem(0, 6, 2)
    res = alignment.RansacResult(
        pose=jnp.array([1.0, -2.0, 0.7]),
        inliers=jnp.asarray(np.arange(8) < 6),
        num_inliers=jnp.asarray(6),
        rmse=jnp.asarray(0.0),
        trial_pose=jnp.zeros(3),
        trial_inliers=jnp.asarray(6),
        matches=jnp.zeros(8, jnp.int32),
    )
    fig, ax = plt.subplots()
    alignment.plot_alignment(res, src, tgt, ax=ax)
    lines = ax.get_lines()
    assert [len(ln.get_xdata()) for ln in lines] == [8, 6, 2]
    expected = src[:6] @ _rot(0.7).T + np.array([1.0, -2.0])
    np.testing.assert_allclose(np.stack([lines[1].get_xdata(), lines[1].get_ydata()], 1), expected)
    plt.close(fig)
