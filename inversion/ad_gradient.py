"""The AD estimator of the fit's gradient: forward-mode tangents over short windows of a
steady flow, restarted at each window and averaged (ensemble sensitivity).

For a member at u with its flow's state, each of ``windows`` consecutive windows runs
``window_steps`` steps with the tangents of u set to zero at the window's start (three
``jvp`` directions, memory flat in time) and coarse-grains ``snapshots`` frames of the window
into a velocity profile P_w and its tangent dP_w/du. The estimate is
g = mean_w grad_P chi2(P_bar) . dP_w/du, with P_bar the windows' mean profile; its standard
error comes from the windows' scatter. The bias is stated, not hidden: a response of the flow
that takes longer than one window (the steady flow's relaxation, seconds) is not seen, and
chaos caps the window (``docs/RESULTS.md``, "Gradient horizon"). ``docs/INVERSION.md``
compares it with the smoothing estimator.

Example::

    ad = WindowedTangents(evaluator, window_steps=320, snapshots=4)
    est = ad(u, states, windows=4)  # est.grad [B, 3], est.grad_std [B, 3]
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from snowjax import coarse_grain as cg
from snowjax.engine import member_params, snapshot
from snowjax.step import simulator

from .coordinates import to_physical
from .misfit import SimulatedProfile

__all__ = ["WindowedTangents", "ADEstimate", "window_mean_gradient", "pair_mean_gradient"]


class ADEstimate(NamedTuple):
    """Per member [B]: grad, grad_std [B, 3] (d chi2 / du and its standard error), loss [B]
    (chi2 of the windows' mean profile), per_window [B, W, 3]."""

    grad: np.ndarray
    grad_std: np.ndarray
    loss: np.ndarray
    per_window: np.ndarray


def window_mean_gradient(per_window):
    """Mean over windows (axis -2) of per-window gradients [..., W, 3] and its standard error
    (scatter / sqrt(W); NaN for one window)."""
    g = np.asarray(per_window, float)
    w = g.shape[-2]
    std = g.std(-2, ddof=1) / np.sqrt(w) if w > 1 else np.full(g.shape[:-2] + g.shape[-1:],
                                                                np.nan)
    return g.mean(-2), std


def pair_mean_gradient(per_member, ok):
    """Per start: the mean gradient over its antithetic pairs and its standard error.

    ``per_member`` [S, 2K, 3]: the members' gradients, ordered as the fit draws them (u + s eps_k
    for k < K, then u - s eps_k); ``ok`` [S, 2K]. A pair counts once, as the mean of its two
    members (their deviations along eps_k cancel), and only when both are good; the standard
    error is the pairs' scatter over sqrt(pairs) (NaN with fewer than two). A start without a
    good pair gets a zero gradient (no step)."""
    per_member, ok = np.asarray(per_member, float), np.asarray(ok, bool)
    k = per_member.shape[1] // 2
    ok = ok & np.isfinite(per_member).all(-1)
    pairs = 0.5 * (per_member[:, :k] + per_member[:, k:])  # [S, K, 3]
    both = ok[:, :k] & ok[:, k:]
    n_s = per_member.shape[0]
    g, g_std = np.zeros((n_s, 3)), np.full((n_s, 3), np.nan)
    for s in range(n_s):
        v = pairs[s][both[s]]
        if len(v):
            g[s] = v.mean(0)
        if len(v) > 1:
            g_std[s] = v.std(0, ddof=1) / np.sqrt(len(v))
    return g, g_std


class WindowedTangents:
    """The AD estimator for the members of an :class:`inversion.fit.Evaluator`.

    Args:
      evaluator: the fit's Evaluator (its engine, misfit and mu_g bounds).
      window_steps: steps per window (tau / dt); snapshots: frames coarse-grained per window
        (every window_steps // snapshots steps).
    """

    def __init__(self, evaluator, window_steps: int, snapshots: int = 4):
        if int(window_steps) < 1 or int(snapshots) < 1 or int(window_steps) < int(snapshots):
            raise ValueError(f"AD windows: need window_steps >= snapshots >= 1, got "
                             f"{window_steps} and {snapshots}")
        eng = evaluator.engine
        cfg = eng.config
        self.evaluator = evaluator
        self.every = int(window_steps) // int(snapshots)
        self.snapshots = int(snapshots)
        sim = simulator(eng.system, cfg, eng.rule)  # rebuilds inside the step (one member)
        y_grid, dx, h = cg.default_grid(2.0 * cfg.height, cfg.r_mean)
        dtype = eng.dtype
        base = eng.spec.params
        mu_bounds = evaluator.spec.mu_bounds
        system, rule, sigma_ref = eng.system, eng.rule, eng.sigma_ref

        def window(u, s):
            th = to_physical(u, mu_bounds)
            p = member_params(base, th[0], th[1], th[2], sigma_ref, cfg.r_mean).astype(dtype)

            def frame(s, _):
                s = jax.lax.fori_loop(0, self.every, lambda _, s: sim.step_fn(s, p), s)
                return s, snapshot(s, system, p, cfg, rule)

            s, snaps = jax.lax.scan(frame, s, None, length=self.snapshots)
            pr = cg.profiles(snaps, cfg.length, y_grid, dx, h)
            prof = SimulatedProfile(pr.y, pr.velocity_x, pr.velocity_x_std, pr.flow_height)
            return prof, s

        def tangents(u, s):
            def one(t):
                (prof, s_out), (dprof, _) = jax.jvp(lambda x: window(x, s), (u,), (t,))
                return prof, s_out, dprof

            eye = jnp.eye(3, dtype=u.dtype)
            return jax.vmap(one, out_axes=(None, None, 0))(eye)

        self._tangents = jax.jit(tangents)
        self._grad_p = jax.jit(jax.grad(lambda prof: evaluator.misfit(prof)))
        self._loss = jax.jit(lambda prof: evaluator.misfit(prof))

    def member(self, u, state, windows: int):
        """One member (u [3], its unbatched State): per-window profiles and tangents, run on
        along the flow. Returns (profiles, tangents [W, 3, ...] as SimulatedProfile leaves,
        the state after the last window)."""
        u = jnp.asarray(u, self.evaluator.engine.dtype)
        profs, tans = [], []
        for _ in range(int(windows)):
            prof, state, dprof = self._tangents(u, state)
            if int(state.error):
                raise FloatingPointError(f"AD window: the member's flow failed (error code "
                                         f"{int(state.error)})")
            profs.append(prof)
            tans.append(dprof)
        return profs, tans, state

    def __call__(self, u, states, windows: int = 4, skip=None) -> ADEstimate:
        """The estimate for members u [B, 3] starting from their batched ``states``; members
        where ``skip`` [B] is true (failed flows) get NaN."""
        u = np.asarray(u, float)
        b, w = u.shape[0], int(windows)
        per = np.full((b, w, 3), np.nan)
        loss = np.full(b, np.nan)
        skip = np.zeros(b, bool) if skip is None else np.asarray(skip, bool)
        for m in range(b):
            if skip[m]:
                continue
            one = jax.tree_util.tree_map(lambda x, m=m: x[m], states)
            try:
                profs, tans, _ = self.member(u[m], one, w)
            except FloatingPointError:
                continue  # a failed member gives no estimate (NaN), as in the smoothing one
            mean = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *profs)
            valid = jnp.all(jnp.isfinite(mean.velocity), 0)
            bar = SimulatedProfile(
                mean.height[0], jnp.where(valid, jnp.mean(mean.velocity, 0), jnp.nan),
                jnp.where(valid, jnp.sqrt(jnp.mean(mean.velocity_std ** 2, 0)), jnp.nan),
                jnp.mean(mean.flow_height))
            gp = self._grad_p(bar)
            loss[m] = float(self._loss(bar))
            for k, dprof in enumerate(tans):
                # chain rule over the leaves; empty bins (NaN) carry no derivative
                terms = [jnp.nan_to_num(jnp.sum(jnp.nan_to_num(g_leaf)[None] * jnp.nan_to_num(t),
                                                axis=tuple(range(1, t.ndim))))
                         for g_leaf, t in zip(gp[1:], dprof[1:], strict=True)]
                per[m, k] = np.asarray(sum(terms), float)
        grad, std = window_mean_gradient(per)
        mask = np.asarray(self.evaluator.spec.mask)
        return ADEstimate(grad * mask, std * mask, loss, per * mask)
