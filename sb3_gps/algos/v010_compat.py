"""Reading models saved by sb3-gps 0.1.0: the only place that knows their layout.

A saved GPS model has two parts (:meth:`~sb3_gps.algos.base.GuidedPolicySearch.save`): SB3's pickled
attributes and the run's arrays in :class:`~sb3_gps.algos.array_store.ArrayStore`. Two things changed since
0.1.0:

* condition ``i``'s trajectory distribution was stored field by field, as ``c{i}_X``, ``c{i}_U``,
  ``c{i}_K``, ``c{i}_k`` and ``c{i}_chol``, without its control bounds (they were the dynamics'); it is now
  one :meth:`~sb3_gps.trajopt.controller.LinearGaussianController.to_arrays` group ``c{i}_controller_*``;
* some names changed (the matching algorithms' ``samples`` are ``training_states``, their ``n_samples`` is
  ``n_training_states``); each class lists its renames in ``renamed_since_v010``, old name -> new name, for
  pickled attributes and per-condition arrays alike.

``load`` rewrites a 0.1.0 model into the current layout with the two functions here, so the algorithms
have one reader.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from sb3_gps.algos.array_store import ArrayStore
from sb3_gps.dynamics.base import Array

CONTROLLER_GROUP = "controller"
"""The name of a condition's controller group in the current layout (``c{i}_controller_<to_arrays key>``)."""

_V010_CONTROLLER_FIELDS = (("X", "X_ref"), ("U", "U_ref"), ("K", "K"), ("k", "k"), ("chol", "chol"))
"""0.1.0's per-condition controller arrays and their ``to_arrays`` keys."""


def rename_attributes(attributes: dict[str, Any], renamed: Mapping[str, str]) -> None:
    """Move attributes restored under their 0.1.0 names to the current ones, in place.

    :param attributes: the model's ``__dict__`` after SB3 restored the saved attributes.
    :param renamed: old name -> new name.
    """
    for old, new in renamed.items():
        if old in attributes:
            attributes[new] = attributes.pop(old)


def upgrade_store(
    store: ArrayStore, n_conditions: int, control_bounds: tuple[Array, Array] | None, renamed: Mapping[str, str]
) -> None:
    """Rewrite a 0.1.0 store in the current layout, in place (a store in the current layout is left alone).

    :param store: the loaded arrays.
    :param n_conditions: the model's number of conditions.
    :param control_bounds: the dynamics' control bounds, which 0.1.0's controllers had.
    :param renamed: per-condition array names changed since, old -> new.
    """
    for i in range(n_conditions):
        if f"c{i}_X" not in store:
            continue
        prefix = f"c{i}_{CONTROLLER_GROUP}_"
        for old, new in _V010_CONTROLLER_FIELDS:
            store.rename(f"c{i}_{old}", prefix + new)
        if control_bounds is not None:
            store.put(prefix + "control_lower", control_bounds[0])
            store.put(prefix + "control_upper", control_bounds[1])
        for old, new in renamed.items():
            if f"c{i}_{old}" in store:
                store.rename(f"c{i}_{old}", f"c{i}_{new}")
