"""The guided-policy-search policy class: an MLP mean with learned diagonal Gaussian noise.

Levine (2014), §5.5: "the learned control policies consisted of neural networks with one hidden layer,
with a soft rectifier ``a = log(1 + exp(z))`` at the first layer and linear connections to the output
layer. Gaussian noise with a diagonal covariance was added to the output to create a stochastic policy."
When a policy's cost is evaluated the noise is removed, which is what ``deterministic=True`` does here.

The thesis varies the hidden layer between 5 and 200 units: 5 and 20 in the algorithm comparisons
(§5.5.1-5.5.2), 50 for planar push recovery (§5.5.4), 100 for uneven-terrain walking (§5.5.3) and 200
for humanoid running (§5.5.5). The default here is the mid-sized 50 units.

Actions are raw env actions and the density is the *unclipped* Gaussian, as for
:class:`~sb3_gps.trajopt.controller.LinearGaussianController`: the GPS objectives compare the policy
with linear-Gaussian trajectory distributions in the same units. Only :meth:`GaussianMlpPolicy.predict`
clips (to the action space, as SB3 does for unsquashed policies; MuJoCo clamps to ``ctrlrange`` anyway).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np
import torch as th
from gymnasium import spaces
from numpy.typing import ArrayLike, NDArray
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import PyTorchObs
from torch import nn

Array = NDArray[np.float64]

#: Hidden units of the default single hidden layer (see the module docstring for the thesis' range).
DEFAULT_HIDDEN_UNITS = 50


class ObservationJacobian(Protocol):
    """What :meth:`GaussianMlpPolicy.mean_and_state_jacobian` needs from a dynamics object.

    :class:`~sb3_gps.dynamics.mujoco.MujocoDynamics` satisfies it.
    """

    def obs_jacobian(self, x: Array) -> tuple[Array, Array]:
        """Observations ``[..., nobs]`` of states ``x[..., nx]`` and ``d obs / d dx`` ``[..., nobs, ndx]``.

        :param x: states.
        """
        ...


def _check_box_1d(space: spaces.Space[Any], what: str) -> int:
    """Size of a 1-D Box space; a clear error for anything else."""
    if not isinstance(space, spaces.Box):
        raise TypeError(
            f"GaussianMlpPolicy needs a gymnasium.spaces.Box {what} space, got {space!r}: the policy is a "
            "Gaussian over continuous vectors fed by a continuous vector observation."
        )
    if len(space.shape) != 1 or space.shape[0] < 1:
        raise ValueError(
            f"GaussianMlpPolicy needs a non-empty 1-D Box {what} space, got shape {space.shape}; "
            "flatten the space first (e.g. gymnasium.wrappers.FlattenObservation)."
        )
    return int(space.shape[0])


class GaussianMlpPolicy(BasePolicy):
    """Gaussian policy ``pi(u | o) = N(mu(o), diag(exp(2 * log_std)))`` with an MLP mean ``mu``.

    The mean network is ``Linear -> activation`` for each entry of ``net_arch`` followed by a linear output
    layer (PyTorch's default initialization throughout). ``log_std`` is a learned, state-independent
    parameter per action dimension, as in the thesis' policies with a learned diagonal covariance.

    The flat parameter vector of :meth:`get_numpy` / :meth:`set_from_numpy` (and of SB3's
    ``parameters_to_vector`` / ``load_from_vector``, overridden to match) lists the mean network's parameters
    (layer by layer, weight before bias) followed, unless excluded, by ``log_std``, so that the mean-only
    vector is a prefix of the full one.

    :param observation_space: a 1-D Box observation space.
    :param action_space: a 1-D Box action space.
    :param net_arch: hidden layer sizes; ``None`` means one hidden layer of :data:`DEFAULT_HIDDEN_UNITS`
        units, as in the thesis. An empty list gives a linear policy.
    :param activation_fn: class of the elementwise nonlinearity after each hidden layer; the thesis' soft
        rectifier ``nn.Softplus`` by default.
    :param log_std_init: initial log standard deviation of every action dimension (0, i.e. unit noise, as
        SB3's Gaussian policies; the GPS M-steps fit it).
    :param squash_output: must be ``False``: a tanh-squashed output would make the policy non-Gaussian,
        while the GPS objectives need an exact Gaussian over raw actions. Accepted for SB3 compatibility.
    :param normalize_images: passed to SB3's ``BaseModel``; irrelevant for vector observations.
    :param dtype: floating dtype of the parameters; ``th.float64`` for exact derivative checks. Saved with
        the policy so that :meth:`load` restores it.
    :raises TypeError: for non-Box spaces or a non-class ``activation_fn``.
    :raises ValueError: for non-1-D spaces, bad ``net_arch``, ``squash_output=True`` or a non-float dtype.
    """

    def __init__(
        self,
        observation_space: spaces.Space[Any],
        action_space: spaces.Space[Any],
        net_arch: Sequence[int] | None = None,
        activation_fn: type[nn.Module] = nn.Softplus,
        log_std_init: float = 0.0,
        squash_output: bool = False,
        normalize_images: bool = False,
        dtype: th.dtype = th.float32,
    ) -> None:
        n_obs = _check_box_1d(observation_space, "observation")
        n_act = _check_box_1d(action_space, "action")
        if squash_output:
            raise ValueError(
                "GaussianMlpPolicy does not squash its output: the thesis' policy has a linear output layer "
                "and GPS needs an exact Gaussian over raw actions. predict() clips to the action space instead."
            )
        if net_arch is not None and not isinstance(net_arch, Sequence):
            # Catches e.g. an SB3 lr_schedule passed positionally, which lands here.
            raise ValueError(f"net_arch must be a list of positive layer sizes, got {net_arch!r}.")
        arch = [DEFAULT_HIDDEN_UNITS] if net_arch is None else list(net_arch)
        if not all(isinstance(h, (int, np.integer)) and not isinstance(h, bool) and h > 0 for h in arch):
            raise ValueError(f"net_arch must be a list of positive layer sizes, got {net_arch!r}.")
        if not (isinstance(activation_fn, type) and issubclass(activation_fn, nn.Module)):
            raise TypeError(f"activation_fn must be an nn.Module class such as nn.Softplus, got {activation_fn!r}.")
        if not (isinstance(dtype, th.dtype) and dtype.is_floating_point):
            raise ValueError(f"dtype must be a floating torch dtype, got {dtype!r}.")
        super().__init__(
            observation_space, action_space, squash_output=False, normalize_images=normalize_images
        )
        self.net_arch = [int(h) for h in arch]
        self.activation_fn = activation_fn
        self.log_std_init = float(log_std_init)
        self.dtype = dtype
        self.n_obs = n_obs
        self.n_actions = n_act

        layers: list[nn.Module] = []
        width = n_obs
        for hidden in self.net_arch:
            layers += [nn.Linear(width, hidden), activation_fn()]
            width = hidden
        layers.append(nn.Linear(width, n_act))
        self.mean_net = nn.Sequential(*layers)
        self.log_std = nn.Parameter(th.full((n_act,), self.log_std_init))
        # Fixed input standardization (identity until set_input_normalization): MuJoCo observations mix
        # positions and velocities of very different scales, which slows any fit of an unnormalized MLP.
        # Buffers, so they are saved with the state dict and excluded from the flat parameter vector.
        self.register_buffer("obs_shift", th.zeros(n_obs))
        self.register_buffer("obs_scale", th.ones(n_obs))
        self.to(dtype)

    # ------------------------------------------------------------------ SB3 plumbing
    def _get_constructor_parameters(self) -> dict[str, Any]:
        """Constructor arguments for :meth:`load` (plain, picklable values only)."""
        data = super()._get_constructor_parameters()
        data.update(
            net_arch=list(self.net_arch),
            activation_fn=self.activation_fn,
            log_std_init=self.log_std_init,
            squash_output=False,
            dtype=self.dtype,
        )
        return data

    def forward(self, obs: th.Tensor, deterministic: bool = False) -> th.Tensor:
        """Actions for observations: the mean, or a sample from the Gaussian.

        :param obs: observations ``[..., nobs]``.
        :param deterministic: return the mean instead of a sample.
        :return: actions ``[..., nu]`` (not clipped).
        """
        mean = self.mean_actions(obs)
        if deterministic:
            return mean
        return mean + self.log_std.exp() * th.randn_like(mean)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        """SB3 hook behind :meth:`predict`: mean (``deterministic``) or sampled actions.

        :param observation: observations ``[N, nobs]``.
        :param deterministic: use the mean instead of sampling.
        :return: actions ``[N, nu]`` (``predict`` clips them to the action space).
        """
        if not isinstance(observation, th.Tensor):
            raise TypeError(f"GaussianMlpPolicy takes tensor observations, got {type(observation).__name__}.")
        return self(observation, deterministic=deterministic)

    # ------------------------------------------------------------------ the Gaussian
    def _as_input(self, obs: th.Tensor | ArrayLike) -> th.Tensor:
        """Observations as a tensor of the parameters' dtype and device (env observations are float32)."""
        t = th.as_tensor(obs, device=self.log_std.device)
        t = t.to(self.log_std.dtype)
        if t.ndim < 1 or t.shape[-1] != self.n_obs:
            raise ValueError(f"observations must have shape [..., nobs={self.n_obs}], got {tuple(t.shape)}.")
        return t

    def mean_actions(self, obs: th.Tensor) -> th.Tensor:
        """The policy mean ``mu(obs)``.

        :param obs: observations ``[..., nobs]`` (cast to the parameters' dtype).
        :return: mean actions ``[..., nu]``.
        """
        return self.mean_net((self._as_input(obs) - self._obs_shift()) / self._obs_scale())

    def _obs_shift(self) -> th.Tensor:
        shift = self.obs_shift
        assert isinstance(shift, th.Tensor)
        return shift

    def _obs_scale(self) -> th.Tensor:
        scale = self.obs_scale
        assert isinstance(scale, th.Tensor)
        return scale

    def set_input_normalization(self, shift: ArrayLike, scale: ArrayLike) -> None:
        """Standardize inputs as ``(obs - shift) / scale`` before the network (e.g. sample mean and std).

        :param shift: ``[nobs]``.
        :param scale: positive ``[nobs]``; entries below 1e-6 are raised to 1e-6.
        :raises ValueError: on wrong shapes or non-finite values.
        """
        sh = np.asarray(shift, dtype=np.float64)
        sc = np.asarray(scale, dtype=np.float64)
        finite = bool(np.all(np.isfinite(sh)) and np.all(np.isfinite(sc)))
        if sh.shape != (self.n_obs,) or sc.shape != (self.n_obs,) or not finite:
            raise ValueError(f"shift and scale must be finite vectors [nobs={self.n_obs}], got {sh.shape}, {sc.shape}.")
        with th.no_grad():
            self._obs_shift().copy_(th.as_tensor(sh))
            self._obs_scale().copy_(th.as_tensor(np.maximum(sc, 1e-6)))

    def distribution(self, obs: th.Tensor) -> th.distributions.Independent:
        """The action distribution, a diagonal Gaussian with event shape ``[nu]``.

        :param obs: observations ``[..., nobs]``.
        :return: ``Independent(Normal(mu(obs), std), 1)``, whose ``log_prob`` sums over action dimensions.
        """
        mean = self.mean_actions(obs)
        return th.distributions.Independent(th.distributions.Normal(mean, self.log_std.exp().expand_as(mean)), 1)

    def log_prob(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Exact log-density of actions under the (unclipped) diagonal Gaussian, differentiable in parameters.

        :param obs: observations ``[..., nobs]``.
        :param actions: actions ``[..., nu]`` (broadcast against the observations' leading dims).
        :return: log-densities ``[...]``.
        """
        mean = self.mean_actions(obs)
        a = th.as_tensor(actions, device=mean.device).to(mean.dtype)
        if a.ndim < 1 or a.shape[-1] != self.n_actions:
            raise ValueError(f"actions must have shape [..., nu={self.n_actions}], got {tuple(a.shape)}.")
        z = (a - mean) * th.exp(-self.log_std)
        return -0.5 * (z * z).sum(-1) - self.log_std.sum() - 0.5 * self.n_actions * math.log(2.0 * math.pi)

    def mean_and_jacobian_obs(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """The mean and its Jacobian with respect to the observation, batched.

        Uses ``torch.func.vmap(jacrev(...))``, so any ``activation_fn`` works. Reverse mode costs one
        vectorized backward pass per action dimension, the cheap direction for GPS policies (``nu < nobs``).

        :param obs: observations ``[..., nobs]``.
        :return: ``mu[..., nu]`` and ``d mu / d obs`` ``[..., nu, nobs]``.
        """
        o = self._as_input(obs)
        lead = o.shape[:-1]
        flat = o.reshape(-1, self.n_obs)
        net, shift, scale = self.mean_net, self._obs_shift(), self._obs_scale()

        def mean_twice(x: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
            y = net((x - shift) / scale)
            return y, y

        if flat.shape[0] == 0:
            # vmap cannot map over an empty batch.
            mean, jac = flat.new_empty(0, self.n_actions), flat.new_empty(0, self.n_actions, self.n_obs)
        else:
            jac, mean = th.func.vmap(th.func.jacrev(mean_twice, has_aux=True))(flat)
        return mean.reshape(*lead, self.n_actions), jac.reshape(*lead, self.n_actions, self.n_obs)

    # ------------------------------------------------------------------ numpy helpers for the GPS passes
    def mean_numpy(self, obs: ArrayLike) -> Array:
        """The policy mean as float64 numpy.

        :param obs: observations ``[..., nobs]``.
        :return: mean actions ``[..., nu]``.
        """
        with th.no_grad():
            return self.mean_actions(self._as_input(obs)).cpu().numpy().astype(np.float64)

    def mean_and_state_jacobian(self, dynamics: ObservationJacobian, X: ArrayLike) -> tuple[Array, Array]:
        """Mean action at states and its Jacobian with respect to the tangent-space state.

        Chain rule ``d mu / d dx = (d mu / d obs) (d obs / d dx)`` with the dynamics' observation Jacobian.

        :param dynamics: provides ``obs_jacobian(X) -> (obs[..., nobs], d obs / d dx [..., nobs, ndx])``,
            e.g. :class:`~sb3_gps.dynamics.mujoco.MujocoDynamics`.
        :param X: states ``[..., nx]``.
        :return: ``mu[..., nu]`` and ``d mu / d dx`` ``[..., nu, ndx]`` (float64).
        """
        obs, d_obs = dynamics.obs_jacobian(np.asarray(X, dtype=np.float64))
        with th.no_grad():
            mean_t, d_mean_t = self.mean_and_jacobian_obs(self._as_input(obs))
        mean = mean_t.cpu().numpy().astype(np.float64)
        d_mean = d_mean_t.cpu().numpy().astype(np.float64)
        return mean, np.matmul(d_mean, np.asarray(d_obs, dtype=np.float64))

    def action_std(self) -> Array:
        """Standard deviations of the action noise ``[nu]`` (float64)."""
        return self.log_std.detach().exp().cpu().numpy().astype(np.float64)

    def action_covariance(self) -> Array:
        """The (state-independent) action covariance ``diag(std ** 2)`` ``[nu, nu]`` (float64)."""
        return np.diag(self.action_std() ** 2)

    def set_action_std(self, std: ArrayLike) -> None:
        """Set the noise standard deviations (e.g. to a covariance fitted in closed form by an M-step).

        :param std: positive standard deviations, a scalar or ``[nu]``.
        :raises ValueError: if any entry is not positive and finite.
        """
        s = np.broadcast_to(np.asarray(std, dtype=np.float64), (self.n_actions,))
        if not np.all(np.isfinite(s) & (s > 0)):
            raise ValueError(f"action standard deviations must be positive and finite, got {s}.")
        with th.no_grad():
            self.log_std.copy_(th.as_tensor(np.log(s)))

    def log_prob_numpy(self, obs: ArrayLike, actions: ArrayLike) -> Array:
        """:meth:`log_prob` as float64 numpy, without gradients.

        :param obs: observations ``[..., nobs]``.
        :param actions: actions ``[..., nu]``.
        :return: log-densities ``[...]``.
        """
        with th.no_grad():
            return self.log_prob(self._as_input(obs), th.as_tensor(np.asarray(actions))).cpu().numpy().astype(
                np.float64
            )

    # ------------------------------------------------------------------ flat parameters for L-BFGS
    def _flat_params(self, include_log_std: bool) -> list[nn.Parameter]:
        return list(self.mean_net.parameters()) + ([self.log_std] if include_log_std else [])

    def num_parameters(self, include_log_std: bool = True) -> int:
        """Length of the flat parameter vector.

        :param include_log_std: count ``log_std`` too.
        """
        return sum(p.numel() for p in self._flat_params(include_log_std))

    def get_numpy(self, include_log_std: bool = True) -> Array:
        """The flat parameter vector as a float64 copy.

        :param include_log_std: append ``log_std`` after the mean network's parameters.
        :return: parameters ``[num_parameters]``.
        """
        params = self._flat_params(include_log_std)
        return th.nn.utils.parameters_to_vector(params).detach().cpu().numpy().astype(np.float64)

    def set_from_numpy(self, theta: ArrayLike, include_log_std: bool = True) -> None:
        """Overwrite the parameters from a flat vector laid out as :meth:`get_numpy`.

        :param theta: parameters ``[num_parameters]``.
        :param include_log_std: whether ``theta`` ends with ``log_std``.
        :raises ValueError: on a wrong length.
        """
        vec = np.asarray(theta, dtype=np.float64)
        n = self.num_parameters(include_log_std)
        if vec.shape != (n,):
            raise ValueError(f"expected a flat parameter vector of shape ({n},), got {vec.shape}.")
        params = self._flat_params(include_log_std)
        with th.no_grad():
            th.nn.utils.vector_to_parameters(th.as_tensor(vec, dtype=self.dtype, device=self.log_std.device), params)

    def parameters_to_vector(self) -> np.ndarray:
        """SB3's flat export, in the layout of :meth:`get_numpy` (not ``self.parameters()`` order, which puts
        ``log_std`` first) so that it round-trips with :meth:`load_from_vector`.

        :return: all parameters ``[num_parameters]`` (float64).
        """
        return self.get_numpy(include_log_std=True)

    def load_from_vector(self, vector: np.ndarray) -> None:
        """SB3's flat loader, in the layout of :meth:`get_numpy` and keeping this policy's dtype (SB3's casts
        to float32).

        :param vector: all parameters, as :meth:`parameters_to_vector` returns them.
        """
        self.set_from_numpy(vector, include_log_std=True)

    def flat_grad(self, include_log_std: bool = True) -> Array:
        """The parameters' ``.grad`` as a flat float64 vector (zeros where no gradient was accumulated).

        :param include_log_std: append the gradient of ``log_std``.
        :return: gradient ``[num_parameters]``.
        """
        grads = [th.zeros_like(p) if p.grad is None else p.grad for p in self._flat_params(include_log_std)]
        return th.cat([g.reshape(-1) for g in grads]).detach().cpu().numpy().astype(np.float64)

    def loss_and_flat_grad(
        self,
        theta: ArrayLike,
        loss_fn: Callable[[GaussianMlpPolicy], th.Tensor],
        include_log_std: bool = True,
    ) -> tuple[float, Array]:
        """Objective and gradient at a flat parameter vector, in the form ``scipy.optimize.minimize(jac=True)``
        takes.

        Sets the parameters to ``theta`` (they keep that value afterwards), zeroes the gradients, evaluates
        ``loss_fn(self)`` and back-propagates.

        :param theta: parameters ``[num_parameters]`` laid out as :meth:`get_numpy`.
        :param loss_fn: maps this policy to a scalar loss tensor.
        :param include_log_std: whether ``theta`` and the gradient include ``log_std``.
        :return: the loss and its gradient ``[num_parameters]`` (float64).
        :raises ValueError: if the loss is not a scalar.
        """
        self.set_from_numpy(theta, include_log_std)
        self.zero_grad(set_to_none=True)
        loss = loss_fn(self)
        if loss.numel() != 1:
            raise ValueError(f"loss_fn must return a scalar tensor, got shape {tuple(loss.shape)}.")
        loss.backward()
        return float(loss.detach().cpu()), self.flat_grad(include_log_std)


#: SB3-style alias, ready for an algorithm's ``policy_aliases = {"MlpPolicy": MlpPolicy}``.
MlpPolicy = GaussianMlpPolicy
