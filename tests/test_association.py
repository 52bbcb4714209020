"""Data association with hidden ids: gated nearest neighbour and JCBB, against hand-built cases,
a brute-force joint-compatibility oracle, and the simulator's true ids."""

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
import scipy.stats

from jaxslam import filters, models, sim
from jaxslam.filters._ekf_slam import DROPPED, INITIALISED, REJECTED, UPDATED

R0 = jnp.diag(jnp.array([0.05**2, 0.01**2]))

# Compiled once per file (eager dispatch of chi2_ppf and the Mahalanobis distances costs far more
# than one compile, and the threshold scan below calls NN 200 times); same functions, same checks.
_nn = jax.jit(filters.associate_nn)
_jcbb = jax.jit(filters.associate_jcbb)
_maha_all = jax.jit(jax.vmap(filters._ekf_slam._mahalanobis_all, in_axes=(None, 0, None)))


def two_landmark_state(pose_cov, landmarks=((5.0, 0.0), (5.0, 1.0)), L=3, motion_q=None):
    st = filters.init_slam_state(filters.Gaussian(mean=jnp.zeros(3), cov=jnp.asarray(pose_cov)), L)
    for j, m in enumerate(landmarks):
        z = models.range_bearing(jnp.zeros(3), jnp.asarray(m))
        st = filters.add_landmark(st, z, j, R0)
    if motion_q is not None:  # pose uncertainty gained after mapping (shared by all landmarks)
        st = filters.slam_predict(models.odometry_motion, st, jnp.zeros(3), jnp.asarray(motion_q))
    return st


def test_nn_decisions_and_distances():
    st = two_landmark_state(np.diag([1e-4, 1e-4, 1e-6]), L=3)
    zs = [
        models.range_bearing(jnp.zeros(3), jnp.array([5.0, 0.02])),  # close to slot 0
        models.range_bearing(jnp.zeros(3), jnp.array([2.0, -3.0])),  # far from both: new
    ]
    slot, event, d2 = _nn(st, zs[0], R0)
    assert int(event) == UPDATED and int(slot) == 0
    # d² against a NumPy computation with the dense H of slot 0
    zhat = np.asarray(models.range_bearing(st.mean[:3], st.mean[3:5]))
    H = np.asarray(jax.jacfwd(lambda x: models.range_bearing(x[:3], x[3:5]))(st.mean))
    S = H @ np.asarray(st.cov) @ H.T + np.asarray(R0)
    nu = np.asarray(zs[0]) - zhat
    np.testing.assert_allclose(d2[0], nu @ np.linalg.solve(S, nu), rtol=1e-9)
    assert np.isinf(float(d2[2]))  # unseen slot is masked
    slot, event, _ = _nn(st, zs[1], R0)
    assert int(event) == INITIALISED and int(slot) == 2
    # between the gate and the new-landmark threshold: rejected
    gate, new = (scipy.stats.chi2.ppf(p, 2) for p in (0.99, 0.999))
    for dy in np.linspace(0.0, 0.5, 201):
        z = models.range_bearing(jnp.zeros(3), jnp.array([5.0, dy]))
        slot, event, d2 = _nn(st, z, R0)
        d = float(jnp.min(d2))
        if gate < d < new:
            assert int(event) == REJECTED and int(slot) == -1
            break
    else:
        pytest.fail("no measurement fell between the two thresholds")
    # all slots taken (a third landmark far from both the measurement and the others fills the
    # last slot; same slot count as above, so the compiled NN is reused)
    full = two_landmark_state(
        np.diag([1e-4, 1e-4, 1e-6]), landmarks=((5.0, 0.0), (5.0, 1.0), (-4.0, 4.0)), L=3
    )
    assert bool(jnp.all(full.seen))
    slot, event, _ = _nn(full, zs[1], R0)
    assert int(event) == DROPPED and int(slot) == -1


def test_jcbb_beats_nn_under_correlated_pose_error():
    # Pose uncertain in y (σ = 0.5 m); the true pose is 0.8 m off, so both measurements are
    # shifted by −0.8 m. NN pairs the second measurement with landmark 0 (the nearer one); the
    # joint test sees one common shift and pairs both correctly.
    st = two_landmark_state(np.diag([1e-6, 1e-6, 1e-8]), motion_q=np.diag([1e-3, 0.25, 1e-6]))
    true_pose = jnp.array([0.0, 0.8, 0.0])
    z = jnp.stack([models.range_bearing(true_pose, jnp.array(m)) for m in ((5.0, 0.0), (5.0, 1.0))])
    nn = [int(_nn(st, z[k], R0)[0]) for k in range(2)]
    assert nn == [0, 0]
    jc = _jcbb(st, z, jnp.array([True, True]), R0)
    np.testing.assert_array_equal(jc, [0, 1])


def brute_force_jcbb(d2, nu, Hx, Hm, P, R, valid, gate, thr):
    K, L = d2.shape
    best, best_nis = None, np.inf
    options = [
        [-1] + ([j for j in range(L) if d2[i, j] < gate] if valid[i] else []) for i in range(K)
    ]
    for hyp in itertools.product(*options):
        pairs = [(i, j) for i, j in enumerate(hyp) if j >= 0]
        if len({j for _, j in pairs}) < len(pairs):
            continue
        if pairs:
            nis = filters._association._joint_nis(pairs, nu, Hx, Hm, P, R)
            # every prefix must be jointly compatible too (JCBB extends compatible sets)
            ok = all(
                filters._association._joint_nis(pairs[:k], nu, Hx, Hm, P, R) < thr[k - 1]
                for k in range(1, len(pairs) + 1)
            )
            if not ok:
                continue
        else:
            nis = 0.0
        if best is None or len(pairs) > len(best) or (len(pairs) == len(best) and nis < best_nis):
            best, best_nis = pairs, nis
    out = -np.ones(K, int)
    for i, j in best:
        out[i] = j
    return out


def test_jcbb_host_equals_brute_force_enumeration():
    rng = np.random.default_rng(0)
    lms = [(4.0, 0.0), (4.0, 0.6), (4.6, 0.3), (3.5, -0.5)]
    st = two_landmark_state(np.diag([0.02, 0.05, 1e-3]), landmarks=lms, L=5)
    for trial in range(4):
        pose = jnp.asarray(rng.normal(0, [0.1, 0.2, 0.02]))
        pick = rng.permutation(4)[:3]
        z = jnp.stack([models.range_bearing(pose, jnp.array(lms[p])) for p in pick])
        z = z + jnp.asarray(rng.normal(0, [0.05, 0.01], (3, 2)))
        valid = jnp.array([True, True, trial != 2])
        d2, nu, Hx, Hm = _maha_all(st, z, R0)
        gate = scipy.stats.chi2.ppf(0.99, 2)
        thr = scipy.stats.chi2.ppf(0.99, 2 * np.arange(1, 4))
        args = tuple(np.asarray(a) for a in (d2, nu, Hx, Hm, st.cov, R0, valid))
        got = filters.jcbb_host(*args, gate, thr)
        np.testing.assert_array_equal(got, brute_force_jcbb(*args, gate, thr))


def hidden(cfg):
    return dataclasses.replace(cfg, known_ids=False)


def run_assoc(run, association, L):
    b0 = filters.Gaussian(mean=run.poses[0], cov=jnp.eye(3) * 1e-8)
    return filters.run_ekf_slam(
        models.odometry_motion,
        b0,
        run.odometry,
        run.odometry_cov,
        run.z,
        run.ids,
        run.valid,
        run.R,
        max_landmarks=L,
        association=association,
    )


def test_nn_with_hidden_ids_on_default_scenario():
    cfg = hidden(dataclasses.replace(sim.default_landmark_config(), num_steps=100))
    run = jax.jit(lambda k: sim.simulate(cfg, key=k))(jr.key(3))
    assert np.all(np.asarray(run.ids) == -1)
    res = jax.jit(lambda r: run_assoc(r, "nn", 20))(run)
    score = filters.association_errors(res.slot, res.event, run.true_ids, run.valid, 20)
    assert score.num_measurements > 200
    assert score.error_rate <= 0.01, score
    assert score.rejected <= 0.05 * score.num_measurements
    # every true landmark seen got exactly one slot
    seen_true = set(np.asarray(run.true_ids)[np.asarray(run.valid)].tolist())
    owners = [o for o in score.slot_truth.tolist() if o >= 0]
    assert sorted(owners) == sorted(seen_true)


@pytest.mark.slow
def test_jcbb_no_worse_than_nn_on_cluttered_world():
    base = sim.default_landmark_config()
    cfg = dataclasses.replace(
        hidden(base),
        landmarks=sim.grid_landmarks((7, 7), 1.6, (-0.8, -0.8)),
        num_steps=60,
        odometry_cov=jnp.diag(jnp.array([0.08**2, 0.05**2, 0.05**2])),
        R=jnp.diag(jnp.array([0.15**2, 0.04**2])),
    )
    runs = jax.jit(jax.vmap(lambda k: sim.simulate(cfg, key=k)))(jr.split(jr.key(1), 3))
    errs = {}
    for a in ("nn", "jcbb"):
        res = jax.jit(jax.vmap(lambda r: run_assoc(r, a, 49)))(runs)
        errs[a] = 0
        for i in range(3):
            sc = filters.association_errors(
                res.slot[i], res.event[i], runs.true_ids[i], runs.valid[i], 49
            )
            errs[a] += sc.wrong + sc.duplicates
            assert np.all(np.isfinite(np.asarray(res.final.cov[i])))
    assert errs["jcbb"] <= errs["nn"], errs
