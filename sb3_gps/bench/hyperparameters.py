"""The settings a benchmark run's model was built with, as JSON, for its ``result.json``.

A builder in :mod:`sb3_gps.bench.registry` may override a class default (rl-zoo3's tables for the SB3
baselines; VariationalGPS' fixed policy std and longer M-step in the benchmark), so a result that records only
the run's spec cannot be reproduced from the class alone. SB3 algorithms and the GPS classes keep every
constructor parameter as an attribute of the same name; this reads them back after construction, so every
algorithm is recorded the same way, with no per-class table to keep in step.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

#: Constructor parameters left out: objects recorded elsewhere (the env and the spec's env id, the policy
#: network), and the run's own paths and verbosity, which say nothing about the algorithm.
SKIPPED_PARAMETERS = frozenset({"self", "policy", "env", "_init_setup_model", "tensorboard_log", "verbose"})
#: Longest ``repr`` kept for a value JSON has no form for (a schedule, a noise object).
MAX_REPR = 200
#: Largest array written out element by element; a bigger one is recorded by its shape.
MAX_ARRAY_SIZE = 64


def jsonable(value: Any) -> Any:
    """``value`` in a form ``json.dump`` writes and a reader understands.

    Scalars, strings, lists, tuples and mappings (keys as strings) keep their structure; NumPy scalars and
    small arrays become numbers and lists; paths become strings; classes and functions their qualified names
    (``torch.nn.modules.activation.ReLU``); anything else its ``repr``, cut to :data:`MAX_REPR` characters.

    :param value: any value.
    :return: the JSON-ready value.
    """
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist() if value.size <= MAX_ARRAY_SIZE else f"array of shape {list(value.shape)}"
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if inspect.isclass(value) or inspect.isfunction(value):
        return f"{value.__module__}.{value.__qualname__}"
    return repr(value)[:MAX_REPR]


def constructor_settings(model: object) -> dict[str, Any]:
    """Every constructor parameter of ``model``'s class and its bases that the model keeps as an attribute,
    JSON-ready.

    Read after construction, so the values are the ones the model runs with (an SB3 ``clip_range`` is its
    schedule by then, recorded by its ``repr``). Parameters in :data:`SKIPPED_PARAMETERS`, ``*args`` and
    ``**kwargs`` are left out, and so is a parameter the model does not keep under its name.

    :param model: a built algorithm (an SB3 ``BaseAlgorithm`` or one of this package's).
    :return: ``{"class": "module.Class", parameter: value, ...}``.
    """
    cls = type(model)
    settings: dict[str, Any] = {"class": jsonable(cls)}
    # A subclass passes its base classes' parameters on through **kwargs, so every __init__ of the MRO counts.
    for klass in cls.__mro__:
        if "__init__" not in vars(klass):
            continue
        for name, param in inspect.signature(vars(klass)["__init__"]).parameters.items():
            if name in settings or name in SKIPPED_PARAMETERS:
                continue
            if param.kind not in (param.VAR_POSITIONAL, param.VAR_KEYWORD) and hasattr(model, name):
                settings[name] = jsonable(getattr(model, name))
    return settings
