"""A nonparametric policy: the local linear feedback law of the nearest stored trajectory point.

Trajectory-based dynamic programming (Atkeson and Stephens, 2008) aggregates local DDP policies and acts with
the policy of the nearest neighbour of the current state. :class:`NearestControllerTable` stores, for every
step ``m`` of every controller, the reference observation ``o_m``, the controller's mean action there
``u_m = U_ref + k`` and its feedback expressed on observations, ``K^o_m = K_m J_m^+`` with ``J_m`` the
observation's Jacobian in the tangent state (its pseudo-inverse maps an observation deviation back to the
state deviation that explains it; unobserved coordinates such as the forward position get no feedback). The
action at an observation ``o`` is ``u_m + K^o_m (o - o_m)`` for the ``m`` nearest in the standardized
observation metric ``||(o - o_m) / scale||``, ``scale`` the stored observations' standard deviation.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sb3_gps.dynamics.base import Array
from sb3_gps.policies.gaussian_mlp import ObservationJacobian
from sb3_gps.trajopt.controller import LinearGaussianController


@dataclass(frozen=True)
class NearestControllerTable:
    """The lookup table of the nearest-neighbour policy (module docstring).

    :param obs_ref: reference observations ``[M, nobs]``.
    :param u_ref: mean actions at them ``[M, nu]``.
    :param K_obs: feedback on observation deviations ``[M, nu, nobs]``.
    :param scale: per-dimension distance scale ``[nobs]`` (positive).
    """

    obs_ref: Array
    u_ref: Array
    K_obs: Array
    scale: Array

    @classmethod
    def from_controllers(
        cls, controllers: Sequence[LinearGaussianController], dynamics: ObservationJacobian
    ) -> NearestControllerTable:
        """The table of every step of every controller.

        :param controllers: the local controllers (their ``X_ref``, ``U_ref + k`` and ``K``).
        :param dynamics: gives observations and their tangent-state Jacobians.
        :raises ValueError: without controllers.
        """
        if not controllers:
            raise ValueError("NearestControllerTable needs at least one controller")
        obs, u, K = [], [], []
        for q in controllers:
            T = q.horizon
            o, J = dynamics.obs_jacobian(q.X_ref[:T])
            obs.append(o)
            u.append(q.U_ref + q.k)
            K.append(np.einsum("tid,tdo->tio", q.K, np.linalg.pinv(J)))
        o_all = np.concatenate(obs)
        scale = np.maximum(o_all.std(axis=0), 1e-6)
        return cls(o_all, np.concatenate(u), np.concatenate(K), scale)

    def nearest(self, obs: Array) -> NDArray[np.intp]:
        """Index of the nearest stored point of each observation ``[..., nobs]`` -> ``[...]``."""
        o = np.asarray(obs, dtype=np.float64)
        z = o[..., None, :] / self.scale - self.obs_ref / self.scale
        return np.asarray(np.argmin(np.einsum("...mi,...mi->...m", z, z), axis=-1), dtype=np.intp)

    def act(self, obs: Array) -> Array:
        """The nearest point's feedback law at observations ``[..., nobs]`` -> actions ``[..., nu]`` (unclipped)."""
        o = np.asarray(obs, dtype=np.float64)
        m = self.nearest(o)
        return np.asarray(self.u_ref[m] + np.einsum("...io,...o->...i", self.K_obs[m], o - self.obs_ref[m]))

    def to_arrays(self) -> dict[str, Array]:
        """The table as plain arrays."""
        return {"obs_ref": self.obs_ref, "u_ref": self.u_ref, "K_obs": self.K_obs, "scale": self.scale}

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, Array]) -> NearestControllerTable:
        """Rebuild a table saved with :meth:`to_arrays`.

        :param arrays: the arrays.
        :raises KeyError: if one is missing.
        """
        return cls(arrays["obs_ref"], arrays["u_ref"], arrays["K_obs"], arrays["scale"])
