"""NCLPTC: the paper's controller, assembled from ppf, sliding, control and learning."""
from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax

from ncptc_jax.laws import learning
from ncptc_jax.laws import references
from ncptc_jax.laws.torque import nclptc_torque
from ncptc_jax.controllers.base import StepInfo
from ncptc_jax.laws.ppf import PPFParams, bounds_from_initial_error
from ncptc_jax.laws.sliding import NFPTSMGains, sliding


class NCLPTCGains(NamedTuple):
    """All traced numbers of NCLPTC.

    ppf: PPFParams;  smc: NFPTSMGains;  Tc, eta: scalars of kappa(s) (eq. 35);
    Gamma_s: (n,) weights in V_s = s^2/(2 Gamma_s);  Lambda: (n,) nominal inertia [kg m^2];
    k0: (n,) damping floor [1/s];  K_r: (n,) robust gain [N m];  delta_r: (n,) its boundary
    layer in sigma [rad/s];  kappa_cap: scalar, cap of kappa*dt;  tau_max: (n,) torque limit;
    theta_hat0: (m,) initial estimate;  learn: LearningGains.
    """

    ppf: PPFParams
    smc: NFPTSMGains
    Tc: jax.Array
    eta: jax.Array
    Gamma_s: jax.Array
    Lambda: jax.Array
    k0: jax.Array
    K_r: jax.Array
    delta_r: jax.Array
    kappa_cap: jax.Array
    tau_max: jax.Array
    theta_hat0: jax.Array
    learn: learning.LearningGains


class NCLPTCState(NamedTuple):
    theta_hat: jax.Array  # (m,)
    d_lo: jax.Array  # (n,)
    d_hi: jax.Array  # (n,)
    filt: learning.FilterState
    exc: learning.ExcitationState


@dataclasses.dataclass(frozen=True)
class NCLPTC:
    """Static structure of NCLPTC.

    arm: the arm protocol (regressor);  dt: control period [s];  t_d: window [s];
    blocks: K of the excitation ring;  switch: 'sat' | 'tanh' | 'softsat';  learning_step:
    'implicit' | 'explicit';  freeze: 'fixed' | 'best';  learn: False freezes theta_hat
    (pure predefined-time control with a fixed model);  monitor: compute lambda_min each step;
    eigh: 'lapack' | 'jacobi', the eigensolver of the learning step (linalg; the monitor's
    lambda_min always uses the fused Jacobi sweep);  refresh: 'step' (Theta_bar follows the
    window every step, eq. 25) | 'block' (refreshed once per excitation block, with the
    learning step's eigendecomposition: no eigensolve in the other steps; learning.py).
    """

    arm: Any
    dt: float
    t_d: float = 1.2
    blocks: int = 12
    switch: str = "sat"
    learning_step: str = "implicit"
    freeze: str = "fixed"
    learn: bool = True
    monitor: bool = True
    eigh: str = "lapack"
    refresh: str = "step"
    name: str = "nclptc"
    learns: bool = True

    @property
    def block_steps(self) -> int:
        return learning.block_steps(self.t_d, self.blocks, self.dt)

    def init(self, g: NCLPTCGains, t0, q0, qd0, ref) -> NCLPTCState:
        q_d, _, _ = references.derivatives(ref, t0)
        d_lo, d_hi = bounds_from_initial_error(g.ppf, q0 - q_d)
        filt = learning.filter_init(self.arm, q0, qd0)
        exc = learning.excitation_init(self.arm.m, self.blocks, q0.dtype)
        return NCLPTCState(g.theta_hat0, d_lo, d_hi, filt, exc)

    def step(self, g: NCLPTCGains, st: NCLPTCState, t, q, qd, ref):
        arm, dt = self.arm, self.dt
        with jax.named_scope("nclptc_sliding"):
            sl = sliding(g.ppf, g.smc, st.d_lo, st.d_hi, ref, t, q, qd, self.switch)
        with jax.named_scope("nclptc_regressor"):
            Y = arm.regressor(q, qd, sl.qd_r, sl.qdd_r)
            Y1, Y2 = learning.split_regressor(arm, q, qd)
            filt = learning.filter_advance(g.learn.a, dt, st.filt, Y1, Y2)
            Wf = learning.filtered_regressor(g.learn.a, filt, Y1)
        with jax.named_scope("nclptc_learning"):
            exc = learning.excitation_step(g.learn, st.exc, Wf, filt.tauf, t, dt, self.block_steps,
                                    self.freeze, self.monitor, refresh=self.refresh, step_eigh=self.eigh)
            if self.learn:
                theta_hat, _ = learning.composite_update(g.learn, st.theta_hat, exc.Theta_bar, exc.N_bar, Y,
                                                  sl.sigma, dt, self.learning_step, self.eigh,
                                                  (exc.U, exc.s) if self.refresh == "block" else None)
            else:
                theta_hat = st.theta_hat
        with jax.named_scope("nclptc_torque"):
            tau, _ = nclptc_torque(Y, theta_hat, sl.sigma, sl.s, g.Gamma_s, g.Tc, g.eta, g.Lambda, g.k0,
                                   g.K_r, g.delta_r, g.kappa_cap, g.tau_max, dt)
        filt = learning.filter_commit(filt, tau)
        info = StepInfo(theta_hat, exc.lam_bar, exc.ie_time)
        return tau, NCLPTCState(theta_hat, st.d_lo, st.d_hi, filt, exc), info
