"""The thesis' simulated models (§5.5): the stock planar MuJoCo envs with smoothed contacts, the thesis'
time steps, a 500-step horizon and noisy motors.

Thesis §5.5: "Each task was simulated with the MuJoCo simulator, using systems of rigid links with noisy
motors at the joints"; Swimmer "simulation step is 0.05s", Hopper "a lower time step of 0.02s was used to
handle contacts", Walker "the time step is 0.01s"; the tasks have "a horizon of 500 time steps" and "motor
noise (up to 10% of the average torque on each joint)"; §6.1: "MuJoCo was used with smoothed contact
dynamics to enable continuous trajectory optimization". The variants registered by ``import sb3_gps``:

* ``sb3_gps/ThesisSwimmer-v0``: 0.05 s (0.01 s physics x 5; stock 0.04 s); no ground contact to smooth.
* ``sb3_gps/ThesisHopper-v0``: 0.02 s (0.002 s x 10; stock 0.008 s); contacts ``solref = (0.04, 1)``,
  ``solimp = (0.7, 0.9, 0.02, 0.5, 2)`` (stock ``(0.02, 1)``, ``(0.8, 0.8, 0.01, 0.5, 2)``).
* ``sb3_gps/ThesisWalker2d-v0`` (and ``sb3_gps/ThesisWalker2dPrancing-v0``): 0.01 s (0.002 s x 5; stock
  0.008 s); contacts ``solref = (0.01, 1)``, ``solimp = (0, 0.95, 0.01, 0.5, 2)`` (stock ``(0.02, 1)``,
  ``(0.9, 0.95, 0.001, 0.5, 2)``), and a default cost that penalizes sinking past 2 cm.

The thesis gives no contact parameters. The hopper's double the stock contact time constant (softer, slower
penetration recovery) and widen the impedance's transition zone, which is what smoothing means in MuJoCo's
soft-contact model. The physics step stays at the stock 0.002 s (0.01 s for Swimmer) and ``frame_skip``
makes the thesis' control step, so the integration is as stable as the stock envs'.

The hopper's contacts let a trajectory optimizer stamp its feet deep into the floor: its nominal gait planned
by :meth:`~sb3_gps.trajopt.planner.TrajectoryPlanner.for_env` with the default cost sinks 10 cm, and the
walker's sank 20.9 cm on the same contacts. The walker's contacts (since 2026-12-25) smooth the onset instead:
the impedance grows from zero at first touch, so the contact force has no step, and a time constant of 0.01 s
keeps the contacts stiff enough that, with its default cost's
:class:`~sb3_gps.costs.ground.GroundPenetrationCost` (:data:`WALKER_GROUND_PENALTY`), its fast default plan
stays within 2.3 cm of the floor (``benchmarks/results/planning/README.md``).

Motor noise: every ``env.step`` adds Gaussian noise of standard deviation ``motor_noise * average_control``
(per actuator, control units; the torque is ``gear * control``) to the commanded action, drawn from the
env's generator (seeded by ``reset(seed=...)``). The thesis does not give the average torque of its gaits.
``average_control`` defaults to a variant's :attr:`~_ThesisModel.gait_average_control`, the per-actuator
average ``|u|`` of its default planned gait, so that ``motor_noise = 0.1`` is the thesis' "10 % of the
average torque on each joint": on the walkers (:data:`WALKER_GAIT_AVERAGE_CONTROL`) a std of 0.013-0.022.
Where a variant declares none (swimmer, hopper) it is half the control range, noise of 5 % of the range (on
the swimmer, whose gait averages ``|u|`` 0.6-0.9, that is below the thesis' 10 %). The noise acts in
``env.step`` and in the GPS classes' sample rollouts: :class:`~sb3_gps.dynamics.mujoco.MujocoDynamics`
reads :attr:`motor_noise_std` and adds noise drawn from the run's generator to the sample rollouts (the
rollouts counted as env steps) only; finite differences, line searches, MPC and planning see the noise-free
model, as the thesis' trajectory optimization does. ``last_motor_noise`` holds the last step's noise.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import mujoco
import numpy as np
from gymnasium.envs.mujoco.hopper_v5 import HopperEnv
from gymnasium.envs.mujoco.swimmer_v5 import SwimmerEnv
from gymnasium.envs.mujoco.walker2d_v5 import Walker2dEnv
from numpy.typing import NDArray

from sb3_gps.costs.ground import GroundPenalty
from sb3_gps.trajopt.tracking import GuidingDefaults, PlanarTrackingFeedback

THESIS_HORIZON = 500
"""The thesis' trajectory length (episodes of the registered variants are truncated there)."""


@dataclass(frozen=True)
class ContactSmoothing:
    """MuJoCo contact softness set on every geom (``geom_solref``, ``geom_solimp``).

    :param solref: ``(time constant, damping ratio)``.
    :param solimp: ``(d0, d_width, width, midpoint, power)`` of the impedance.
    """

    solref: tuple[float, float]
    solimp: tuple[float, float, float, float, float]

    @classmethod
    def from_values(cls, values: Sequence[float]) -> ContactSmoothing:
        """The parameters as a command line gives them: ``solref`` (2 numbers), then ``solimp`` (5).

        :param values: the 7 numbers.
        :return: the contact parameters.
        :raises ValueError: unless there are exactly 7 numbers.
        """
        v = [float(x) for x in values]
        if len(v) != 7:
            raise ValueError(f"contact parameters are solref (2) and solimp (5): 7 numbers, got {len(v)}")
        return cls((v[0], v[1]), (v[2], v[3], v[4], v[5], v[6]))

    def apply(self, model: mujoco.MjModel) -> None:
        """Set the parameters on every geom of ``model`` (in place).

        :param model: the model.
        """
        model.geom_solref[:] = np.asarray(self.solref)
        model.geom_solimp[:] = np.asarray(self.solimp)


SMOOTH_CONTACTS = ContactSmoothing(solref=(0.04, 1.0), solimp=(0.7, 0.9, 0.02, 0.5, 2.0))
"""The smoothed contacts of the Hopper variant (module docstring)."""

WALKER_CONTACTS = ContactSmoothing(solref=(0.01, 1.0), solimp=(0.0, 0.95, 0.01, 0.5, 2.0))
"""The smoothed contacts of the Walker variants: the impedance rises smoothly from 0 at first touch to 0.95 at
1 cm deep (stock: a step to 0.9), and the time constant is half the stock one, which keeps a fast planned gait
within the issue's 3 cm of the floor (module docstring)."""

WALKER_GROUND_PENALTY = GroundPenalty(weight=10.0, allowance=0.02, bound=0.03)
"""The Walker variants' penalty on sinking past 2 cm (10 per end sphere at 3 cm), added to their default cost
(:func:`~sb3_gps.costs.stock.default_cost`)."""

WALKER_GAIT_AVERAGE_CONTROL = (0.140, 0.141, 0.217, 0.128, 0.152, 0.156)
"""The walkers' average ``|u|`` per actuator (thigh, leg, foot; right then left): the smaller of the default
walking plan's (0.141, 0.158, 0.225, 0.134, 0.167, 0.191) and the prancing plan's (0.140, 0.141, 0.217, 0.128,
0.152, 0.156) on each, so that the default motor noise is at most the thesis' 10 % on both gaits
(``benchmarks/results/planning/walker_contacts/``). Before 2026-12-25 the default was 0.5 (half the range),
noise 2.2-3.9 times the thesis' on these gaits."""

WALKER_GUIDING = GuidingDefaults(
    feedback=PlanarTrackingFeedback(
        forward=0.0, root=3.0, joints=1.0, forward_velocity=1.0, root_velocity=0.3, joint_velocity=0.1, control=3.0
    ),
    action_std=0.02,
)
"""The walkers' guiding distributions: TVLQR tracking gains in place of the soft-optimal ones, at a median
action std of 0.02 of half the range. Under the thesis' motor noise, 86 % of 80 such samples of the default
plan stay healthy for 500 steps; with the soft-optimal gains, 6 % (0 at the GPS classes' usual 0.1). The law
leaves the forward position free: a policy sees neither it nor the time, so it could not copy a pull back to
where the nominal is at time t (with that term, 91 %, but ISGPS learned no gait;
``benchmarks/results/planning/README.md``, "Guiding distributions at the thesis' motor noise")."""


class MotorNoise:
    """Gaussian noise on the commanded action of every ``env.step`` (module docstring).

    :param motor_noise: noise standard deviation as a fraction of ``average_control`` (0 turns it off).
    :param average_control: the average ``|u|`` of each actuator (control units), a scalar or ``[nu]``.
    :param nu: number of actuators.
    :raises ValueError: for a negative fraction or non-positive average.
    """

    def __init__(self, motor_noise: float, average_control: float | Sequence[float], nu: int) -> None:
        avg = np.broadcast_to(np.asarray(average_control, dtype=np.float64), (nu,)).copy()
        if not motor_noise >= 0.0 or not np.all(avg > 0.0):
            raise ValueError(f"need motor_noise >= 0 and average_control > 0, got {motor_noise} and {average_control}")
        self.std: NDArray[np.float64] = float(motor_noise) * avg

    def draw(self, rng: np.random.Generator) -> NDArray[np.float64]:
        """One step's noise ``[nu]`` (zeros, without drawing, when the noise is off).

        :param rng: the env's generator.
        """
        if not np.any(self.std > 0.0):
            return np.zeros_like(self.std)
        return np.asarray(self.std * rng.standard_normal(self.std.shape))


class _ThesisModel:
    """What the three variants add to their stock env (listed before it in the bases, so this ``__init__`` and
    ``do_simulation`` wrap the stock ones): the thesis' step, smoothed contacts, noisy motors.

    :param motor_noise: noise std as a fraction of ``average_control`` (default 0.1).
    :param average_control: average ``|u|`` per actuator (control units); ``None`` means the variant's
        :attr:`gait_average_control`, or half the control range where it declares none.
    :param smooth_contacts: set the variant's :attr:`thesis_contacts` (default ``True``; ``False`` keeps the
        stock contacts).
    :param frame_skip: physics steps per control step; ``None`` means the variant's :attr:`thesis_frame_skip`.
    :param kwargs: the stock env's other arguments.
    """

    thesis_frame_skip: ClassVar[int]
    """Physics steps per control step that make the thesis' time step."""
    thesis_contacts: ClassVar[ContactSmoothing | None]
    """The variant's smoothed contacts (``None``: a model without ground contact)."""
    ground_penalty: ClassVar[GroundPenalty | None] = None
    """The :class:`~sb3_gps.costs.ground.GroundPenetrationCost` that the variant's default cost adds for its
    contacts (:class:`~sb3_gps.costs.ground.GroundPenaltyPreference`), or ``None``."""
    gait_average_control: ClassVar[tuple[float, ...] | None] = None
    """The average ``|u|`` per actuator of the variant's default gait, which scales its default motor noise
    (``None``: half the control range)."""
    guiding_defaults: ClassVar[GuidingDefaults | None] = None
    """The guiding distributions that suit the variant (:class:`~sb3_gps.trajopt.tracking.GuidingPreference`),
    or ``None``."""
    inward_control_differences: ClassVar[bool] = False
    """The finite difference of a control at its upper bound that the models' planner settings were tuned
    under (:class:`~sb3_gps.dynamics.base.ControlDifferencePreference`): the clamped one, a zero column of
    ``B``. With the inward difference the thesis walker's plan falls at step 255 of 500
    (``benchmarks/results/planning/README.md``)."""
    model: mujoco.MjModel
    np_random: np.random.Generator

    def __init__(
        self,
        motor_noise: float = 0.1,
        average_control: float | Sequence[float] | None = None,
        smooth_contacts: bool = True,
        frame_skip: int | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(frame_skip=self.thesis_frame_skip if frame_skip is None else frame_skip, **kwargs)  # type: ignore[call-arg]
        if smooth_contacts and self.thesis_contacts is not None:
            self.thesis_contacts.apply(self.model)
        nu = int(self.model.nu)
        if average_control is None and self.gait_average_control is not None:
            average_control = self.gait_average_control
        if average_control is None:
            lo, hi = self.model.actuator_ctrlrange[:, 0], self.model.actuator_ctrlrange[:, 1]
            average_control = 0.5 * (hi - lo) / 2.0
        self.motor = MotorNoise(motor_noise, average_control, nu)
        self.last_motor_noise: NDArray[np.float64] = np.zeros(nu)

    @property
    def motor_noise_std(self) -> NDArray[np.float64]:
        """The motor noise's standard deviation ``[nu]`` (:class:`~sb3_gps.dynamics.base.NoisyMotors`)."""
        return self.motor.std.copy()

    def do_simulation(self, ctrl: Any, n_frames: int) -> None:
        """The stock env's simulation (next in the MRO) of the commanded action plus this step's motor noise."""
        self.last_motor_noise = self.motor.draw(self.np_random)
        super().do_simulation(np.asarray(ctrl, dtype=np.float64) + self.last_motor_noise, n_frames)  # type: ignore[misc]


class ThesisSwimmerEnv(_ThesisModel, SwimmerEnv):
    """Swimmer-v5 at the thesis' 0.05 s step (5 x 0.01 s) with noisy motors; parameters of
    :class:`_ThesisModel` (module docstring)."""

    thesis_frame_skip = 5
    thesis_contacts = None


class ThesisHopperEnv(_ThesisModel, HopperEnv):
    """Hopper-v5 at the thesis' 0.02 s step (10 x 0.002 s), :data:`SMOOTH_CONTACTS`, noisy motors; parameters of
    :class:`_ThesisModel` (module docstring)."""

    thesis_frame_skip = 10
    thesis_contacts = SMOOTH_CONTACTS


class ThesisWalker2dEnv(_ThesisModel, Walker2dEnv):
    """Walker2d-v5 at the thesis' 0.01 s step (5 x 0.002 s), :data:`WALKER_CONTACTS` with
    :data:`WALKER_GROUND_PENALTY`, noisy motors at :data:`WALKER_GAIT_AVERAGE_CONTROL`, guiding distributions
    :data:`WALKER_GUIDING`; parameters of :class:`_ThesisModel` (module docstring)."""

    thesis_frame_skip = 5
    thesis_contacts = WALKER_CONTACTS
    ground_penalty = WALKER_GROUND_PENALTY
    gait_average_control = WALKER_GAIT_AVERAGE_CONTROL
    guiding_defaults = WALKER_GUIDING
