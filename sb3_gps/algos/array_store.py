"""Persisting the numeric state of a GPS run through SB3's ``save``/``load`` with ``weights_only=True``."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch as th
from torch import nn
from torch.nn.modules.module import _IncompatibleKeys

from sb3_gps.dynamics.base import Array


class ArrayStore(nn.Module):
    """A bag of named float64 arrays kept as buffers, so that they travel in a state dict.

    SB3 saves the state dicts of the modules that ``_get_torch_save_params`` names and loads them back with
    ``torch.load(..., weights_only=True)``; a GPS run's trajectory distributions, duals and sample sets are
    plain arrays whose shapes are only known at run time. ``load_state_dict`` therefore replaces the
    store's contents instead of copying into buffers of fixed shapes.
    """

    def put(self, name: str, value: Any) -> None:
        """Store an array (copied, as float64 unless integral).

        :param name: a buffer name (no dots).
        :param value: array-like.
        """
        arr = np.asarray(value)
        dtype = th.int64 if np.issubdtype(arr.dtype, np.integer) else th.float64
        tensor = th.as_tensor(np.array(arr, dtype=np.int64 if dtype == th.int64 else np.float64), dtype=dtype)
        if name in self._buffers:
            del self._buffers[name]
        self.register_buffer(name, tensor)

    def get(self, name: str) -> Array:
        """A stored array as numpy.

        :param name: its name.
        :raises KeyError: if nothing is stored under ``name``.
        """
        buf = self._buffers.get(name)
        if buf is None:
            raise KeyError(f"nothing stored under {name!r}")
        return buf.detach().cpu().numpy().copy()

    def put_group(self, prefix: str, arrays: Mapping[str, Any]) -> None:
        """Store several arrays under ``prefix + name`` each (e.g. a controller's :meth:`to_arrays`).

        :param prefix: the group's prefix; end it with ``_`` so that no other group's names start with it.
        :param arrays: name -> array-like.
        """
        for name, value in arrays.items():
            self.put(prefix + name, value)

    def get_group(self, prefix: str) -> dict[str, Array]:
        """The arrays stored with :meth:`put_group` under ``prefix``, keyed by their names without it.

        :param prefix: the group's prefix.
        :return: name -> array (empty if nothing starts with ``prefix``).
        """
        return {name[len(prefix) :]: self.get(name) for name in list(self._buffers) if name.startswith(prefix)}

    def rename(self, old: str, new: str) -> None:
        """Move the array stored under ``old`` to ``new`` (replacing anything there).

        :param old: its current name.
        :param new: its new name.
        :raises KeyError: if nothing is stored under ``old``.
        """
        tensor = self._buffers.get(old)
        if tensor is None:
            raise KeyError(f"nothing stored under {old!r}")
        del self._buffers[old]
        if new in self._buffers:
            del self._buffers[new]
        self.register_buffer(new, tensor)

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and self._buffers.get(name) is not None

    def clear(self) -> None:
        """Remove every array."""
        for name in list(self._buffers):
            del self._buffers[name]

    def load_state_dict(  # type: ignore[override]
        self, state_dict: Mapping[str, Any], strict: bool = True, assign: bool = False
    ) -> _IncompatibleKeys:
        """Replace the contents with ``state_dict`` (any names and shapes).

        :param state_dict: name -> tensor.
        :param strict: ignored (every entry is taken).
        :param assign: ignored.
        :return: no missing or unexpected keys.
        """
        self.clear()
        for name, value in state_dict.items():
            self.register_buffer(name, th.as_tensor(value).detach().clone())
        return _IncompatibleKeys([], [])
