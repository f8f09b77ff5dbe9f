"""The ask/tell search methods (studies/search.py): each is the algorithm it names, its state
is arrays that rebuild it, and it minimises."""

import cma
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from dsude_jax.studies import search


def _bowl(X):
    """A quadratic bowl with its minimum at 0.3 in every coordinate."""
    return np.sum((np.atleast_2d(X) - 0.3) ** 2, axis=1)


def test_cmaes_is_pycma_and_its_state_rebuilds_it():
    """ask/tell gives pycma's own candidates, generation by generation, with the bounds
    clipped; a fresh method rebuilds the strategy from the state's arrays alone (the same
    mean, the same next candidates); a changed history and candidates that were not asked
    are refused."""
    m = search.CMAES(popsize=6, sigma0=0.2, seed=3, bounds=(0.0, 1.0))
    es = cma.CMAEvolutionStrategy(
        np.full(4, 0.5), 0.2, {"popsize": 6, "randn": search.Randn(3), "verbose": -9, "seed": np.nan, "bounds": [0, 1]}
    )
    s = m.init(np.full(4, 0.5))
    for _ in range(8):
        X, s = m.ask(s)
        Y = np.clip(np.asarray(es.ask()), 0.0, 1.0)
        np.testing.assert_array_equal(X, Y)
        assert np.all((X >= 0) & (X <= 1))
        s = m.tell(s, X, _bowl(X))
        es.tell(list(Y), _bowl(Y).tolist())
    assert s.asked.shape == (8, 6, 4) and s.told.shape == (8, 6)
    np.testing.assert_array_equal(m.mean(s), es.mean)
    assert np.abs(m.mean(s) - 0.3).max() < np.abs(0.5 - 0.3)  # it went downhill

    fresh = search.CMAES(popsize=6, sigma0=0.2, seed=3, bounds=(0.0, 1.0))
    arrays = search.CMAESState(*(np.array(a) for a in s))
    np.testing.assert_array_equal(fresh.mean(arrays), es.mean)
    np.testing.assert_array_equal(fresh.ask(arrays)[0], m.ask(s)[0])

    bad = arrays._replace(asked=arrays.asked.copy())
    bad.asked[2, 0, 0] += 1e-3
    with pytest.raises(ValueError, match="generation 3 does not replay"):
        search.CMAES(popsize=6, sigma0=0.2, seed=3, bounds=(0.0, 1.0)).strategy(bad)
    with pytest.raises(ValueError, match="tell the candidates that ask gave"):
        m.tell(s, np.full((6, 4), 0.5), np.zeros(6))


def test_gaussian_steps_keep_their_stream_and_the_best_point():
    """The Generator's state goes through six words and on with the same stream; the centre
    moves to a candidate only where it is better than every point told before; the search
    descends."""
    rng = np.random.default_rng(7)
    rng.standard_normal(3)  # a stream part way through
    words = search._words(rng)
    assert words.dtype == np.uint64 and words.shape == (6,)
    np.testing.assert_array_equal(search._generator(words).standard_normal(5), rng.standard_normal(5))

    m = search.GaussianSteps(popsize=8, sigma=0.1, seed=2)
    s = m.init(np.zeros(3), float(_bowl(np.zeros(3))[0]))
    X, s1 = m.ask(s)
    assert not np.array_equal(s1.rng, s.rng)
    np.testing.assert_array_equal(m.ask(s)[0], X)  # ask is a function of the state
    worse = m.tell(s1, X, np.full(8, 10.0))
    np.testing.assert_array_equal(worse.centre, s.centre)
    f = _bowl(X)
    better = m.tell(s1, X, f)
    np.testing.assert_array_equal(better.centre, X[np.argmin(f)])
    for _ in range(100):
        X, better = m.ask(better)
        better = m.tell(better, X, _bowl(X))
    assert better.best < 0.01 < float(_bowl(np.zeros(3))[0])

    held = search.GaussianSteps(popsize=8, sigma=0.1, seed=2, free=np.array([True, False, True]))
    X, _ = held.ask(held.init(np.zeros(3)))
    assert np.all(X[:, 1] == 0.0) and np.all(X[:, 0] != 0.0)


def test_projected_adam_is_optax_adam_per_point_in_the_box():
    """Each point takes optax's Adam step with its own moments and count (a restarted point's
    next step is a first step), clipped into the box; points told not to move stay."""
    m = search.ProjectedAdam(learning_rate=0.05)
    x0 = np.array([[0.5, 0.5], [0.99, 0.1], [0.2, 0.8]])
    s = m.init(x0)
    tx = optax.adam(0.05)
    with jax.enable_x64(True):  # the reference in the precision of the points
        ref = [tx.init(jnp.asarray(x)) for x in x0]
    rng = np.random.default_rng(0)
    xs = [x.copy() for x in x0]
    for k in range(6):
        g = rng.standard_normal((3, 2))
        g[1, 0] = -5.0  # drives point 1 against the box's upper side
        s = m.tell(s, s.x, np.zeros(3), g, move=np.array([True, True, k != 3]))
        for i in range(3):
            with jax.enable_x64(True):
                u, ref[i] = tx.update(jnp.asarray(g[i]), ref[i])
            if not (i == 2 and k == 3):
                xs[i] = np.clip(xs[i] + np.asarray(u), 0.0, 1.0)
        np.testing.assert_array_equal(s.x, np.stack(xs))
    assert s.x[1, 0] == 1.0 and np.all((s.x >= 0) & (s.x <= 1))
    np.testing.assert_array_equal(np.asarray(s.opt[0].count), [6, 6, 6])

    s = m.restart(s, [1], np.array([[0.5, 0.5]]))
    np.testing.assert_array_equal(np.asarray(s.opt[0].count), [6, 0, 6])
    g = np.ones((3, 2))
    after = m.tell(s, s.x, np.zeros(3), g)
    # Adam's first step is the learning rate against the gradient's sign, whatever its size
    np.testing.assert_allclose(after.x[1], [0.45, 0.45], rtol=0, atol=1e-9)  # less eps = 1e-8 of it
    assert after.x.dtype == np.float64

    x = np.full((1, 2), 0.9)
    s = m.init(x)
    for _ in range(200):
        X, s = m.ask(s)
        s = m.tell(s, X, _bowl(X), 2 * (X - 0.3))
    np.testing.assert_allclose(s.x, 0.3, atol=0.02)
