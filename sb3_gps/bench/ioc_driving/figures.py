"""The driving experiment's pictures: Fig. 4.7's learned cost maps and a GIF of one learned path per style.

Its own module because it is the only part that needs the ``bench`` extra's plotting packages
(:func:`require_bench_extra` checks them before anything is computed); they are imported inside the functions.
"""

from __future__ import annotations

import importlib
import io
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from sb3_gps.bench.ioc_driving.files import _atomic_write
from sb3_gps.costs.base import Array, Cost
from sb3_gps.envs.driving import CAR_LENGTH, CAR_WIDTH, Scenario


def require_bench_extra(gif: bool = True) -> None:
    """Check that the plotting packages of the ``bench`` extra import, before anything is computed or written.

    :param gif: also check imageio (the GIFs).
    :raises ModuleNotFoundError: naming the missing package and ``pip install sb3-gps[bench]``.
    """
    for name in ("matplotlib", "imageio") if gif else ("matplotlib",):
        try:
            importlib.import_module(name)
        except ImportError as exc:
            raise ModuleNotFoundError(
                f"the driving experiment needs {name} for its figures: pip install sb3-gps[bench]", name=name
            ) from exc


def cost_map(cost: Cost, scenario: Scenario, t: float, speed: float, car: int, grid: tuple[Array, Array]) -> Array:
    """The learned per-step cost over ego positions around one car at time ``t`` (zero actions, heading 0).

    :param cost: the cost.
    :param scenario: the traffic.
    :param t: time [s].
    :param speed: ego speed [m/s].
    :param car: index of the centred car.
    :param grid: offsets ``(dx[nx], y[ny])``: longitudinal offsets from the car [m] and lateral positions [m].
    :return: costs ``[ny, nx]``.
    """
    cx = scenario.car_positions(t)[car, 0]
    DX, Y = np.meshgrid(grid[0], grid[1])
    X = np.zeros(DX.shape + (2, 6))
    X[..., 0] = (cx + DX)[..., None]
    X[..., 1] = Y[..., None]
    X[..., 3] = speed
    X[..., 5] = t
    X[..., 1, 5] = t  # a one-step trajectory; only its first (running) cost is used
    return np.asarray(cost.value(X, np.zeros(DX.shape + (1, 2))))[..., 0]


def plot_cost_maps(
    costs: dict[str, Cost], scenario: Scenario, speeds: dict[str, float], t: float, car: int, path: Path, title: str
) -> None:
    """Fig. 4.7: one top-down cost map per style around ``car`` at time ``t`` (other cars drawn too).

    :param costs: learned cost per style.
    :param scenario: the traffic.
    :param speeds: ego speed per style for the maps [m/s] (the holdout demos' mean).
    :param t: time [s].
    :param car: the centred car.
    :param path: the PNG to write.
    :param title: figure title.
    """
    import matplotlib

    matplotlib.use("Agg")  # headless: the experiment runs on servers without a display
    import matplotlib.pyplot as plt

    dx = np.linspace(-40.0, 40.0, 161)
    lo, hi = scenario.road_edges
    y = np.linspace(lo, hi, 49)
    fig, axes = plt.subplots(len(costs), 1, figsize=(8, 2.0 * len(costs) + 0.6), squeeze=False)
    cars = scenario.car_positions(t)
    cx = cars[car, 0]
    for ax, (style, cost) in zip(axes[:, 0], costs.items(), strict=True):
        c = cost_map(cost, scenario, t, speeds[style], car, (dx, y))
        # Colour by rank-robust limits so one huge value (inside a car) does not wash out the map.
        vmin, vmax = np.percentile(c, [2, 98])
        im = ax.imshow(c, extent=(dx[0], dx[-1], y[-1], y[0]), aspect="auto", cmap="viridis", vmin=vmin, vmax=vmax)
        for p in cars:
            if abs(p[0] - cx) < 45.0:
                ax.add_patch(
                    plt.Rectangle(
                        (p[0] - cx - CAR_LENGTH / 2, p[1] - CAR_WIDTH / 2),
                        CAR_LENGTH,
                        CAR_WIDTH,
                        facecolor="none",
                        edgecolor="white",
                        lw=1.5,
                    )
                )
        for yl in np.arange(scenario.n_lanes + 1) * scenario.lane_width - scenario.lane_width / 2:
            ax.axhline(yl, color="w", lw=0.5, ls="--", alpha=0.6)
        ax.set_xlim(dx[0], dx[-1])
        ax.set_ylim(y[-1], y[0])
        ax.set_title(f"{style} (ego at {speeds[style] * 3.6:.0f} km/h)", fontsize=9)
        ax.set_ylabel("y [m]")
        fig.colorbar(im, ax=ax, label="cost")
    axes[-1, 0].set_xlabel("x relative to the centre car [m] (traffic drives to the right)")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    _atomic_write(path, lambda fh: fh.write(buf.getvalue()), binary=True)


def write_gif(scenario: Scenario, X: Array, path: Path, every: int = 2, fps: int = 5) -> None:
    """A GIF of one path, rendered with highway-env's graphics.

    :param scenario: the traffic.
    :param X: states ``[T + 1, 6]``.
    :param path: the GIF to write.
    :param every: keep every ``every``-th state.
    :param fps: frames per second (``10 / every`` plays in real time at ``dt = 0.1``).
    """
    import imageio.v2 as imageio

    from sb3_gps.envs.driving.render import HighwayRenderer

    renderer = HighwayRenderer(scenario, width=480, scaling=4.0)
    try:
        frames: list[ArrayLike] = [renderer.frame(x) for x in X[::every]]
    finally:
        renderer.close()
    buf = io.BytesIO()
    imageio.mimsave(buf, frames, format="GIF", duration=1.0 / fps, loop=0)
    _atomic_write(path, lambda fh: fh.write(buf.getvalue()), binary=True)
