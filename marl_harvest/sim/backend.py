"""The few array operations the simulator needs, for torch tensors and for numpy arrays.

The rules themselves are the per-row loops of :mod:`marl_harvest.sim.kernel`, which work on
numpy arrays: ``host`` gives one without a copy (a numpy array itself, or a CPU tensor's
memory through ``.numpy()``), so the kernels update the simulator's own arrays in place. A
tensor on another device is copied to the host and back (``write_back``): it works, slowly.
Torch holds the large batches of training; numpy the batch-of-one environments, where torch's
per-call overhead (a few microseconds per operation) would dominate.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from marl_harvest.errors import HarvestError

Array = torch.Tensor | np.ndarray  # by backend: TorchOps gives tensors, NumpyOps arrays


class TorchOps:
    name = "torch"

    def __init__(self, dtype: torch.dtype = torch.float64, device: str | torch.device = "cpu"):
        self.float, self.long, self.bool = dtype, torch.long, torch.bool
        self.device = torch.device(device)
        if dtype not in (torch.float32, torch.float64):
            raise HarvestError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        self.np_float = np.dtype(np.float32 if dtype == torch.float32 else np.float64)
        #: Whether ``host`` shares the tensors' memory (CPU), or copies (another device).
        self.on_host = self.device.type == "cpu"

    def host(self, x: torch.Tensor) -> np.ndarray:
        """The tensor as a numpy array: its own memory on the CPU, else a copy."""
        return x.numpy() if self.on_host else x.to("cpu", copy=True).numpy()

    def host_arg(self, x: Any, dtype: Any) -> np.ndarray:
        """An argument (tensor, array or list) as a contiguous numpy array of ``dtype``."""
        if isinstance(x, torch.Tensor):
            x = x.detach().cpu().numpy()
        return np.ascontiguousarray(x, dtype=dtype)

    def from_host(self, x: np.ndarray) -> torch.Tensor:
        """A kernel's output as a tensor (the same memory on the CPU)."""
        t = torch.from_numpy(x)
        return t if self.on_host else t.to(self.device)

    @staticmethod
    def write_back(dst: torch.Tensor, src: np.ndarray) -> None:
        dst.copy_(torch.from_numpy(src))

    def asarray(self, x: Any, dtype: Any = None) -> torch.Tensor:
        if isinstance(x, torch.Tensor):  # the simulator's arrays are data: no autograd
            x = x.detach()
        return torch.as_tensor(x, dtype=self.float if dtype is None else dtype, device=self.device)

    def zeros(self, shape: tuple[int, ...], dtype: Any = None) -> torch.Tensor:
        return torch.zeros(shape, dtype=self.float if dtype is None else dtype, device=self.device)

    def full(self, shape: tuple[int, ...], value: Any, dtype: Any) -> torch.Tensor:
        return torch.full(shape, value, dtype=dtype, device=self.device)

    def arange(self, n: int) -> torch.Tensor:
        return torch.arange(n, device=self.device)

    @staticmethod
    def cat(xs: list[torch.Tensor], axis: int) -> torch.Tensor:
        return torch.cat(xs, axis)

    @staticmethod
    def norm(x: torch.Tensor) -> torch.Tensor:
        # Spelled out like NumpyOps.norm: both backends give the same bits, so the same
        # actions end at exactly the same time and ties are decided alike.
        return (x[..., 0] * x[..., 0] + x[..., 1] * x[..., 1] + x[..., 2] * x[..., 2]).sqrt()

    @staticmethod
    def amin(x: torch.Tensor, axis: int) -> torch.Tensor:
        return x.amin(axis)

    def to_long(self, x: torch.Tensor) -> torch.Tensor:
        return x.long()

    def to_float(self, x: torch.Tensor) -> torch.Tensor:
        return x.to(self.float)

    @staticmethod
    def copy(x: torch.Tensor) -> torch.Tensor:
        return x.clone()

    @staticmethod
    def flatnonzero(x: torch.Tensor) -> list[int]:
        return x.flatten().nonzero().flatten().tolist()

    @staticmethod
    def first_true(x: torch.Tensor) -> torch.Tensor:
        """(B,) the index of each row's first True of a (B, A) bool array (0 where none)."""
        return x.to(torch.uint8).argmax(1)

    @staticmethod
    def gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """``x[b, idx[b, i]]`` for a (B, A) array and (B, I) indices."""
        return x.gather(1, idx)

    @staticmethod
    def numpy(x: torch.Tensor) -> np.ndarray:
        return x.detach().cpu().numpy()


class NumpyOps:
    name = "numpy"

    on_host = True

    def __init__(self, dtype: Any = np.float64):
        self.float, self.long, self.bool = np.dtype(dtype), np.dtype(np.int64), np.dtype(bool)
        if self.float not in (np.float32, np.float64):
            raise HarvestError(f"dtype must be float32 or float64, got {self.float}")
        self.np_float = self.float

    @staticmethod
    def host(x: np.ndarray) -> np.ndarray:
        return x

    @staticmethod
    def host_arg(x: Any, dtype: Any) -> np.ndarray:
        if isinstance(x, torch.Tensor):
            x = x.detach().cpu().numpy()
        return np.ascontiguousarray(x, dtype=dtype)

    @staticmethod
    def from_host(x: np.ndarray) -> np.ndarray:
        return x

    @staticmethod
    def write_back(dst: np.ndarray, src: np.ndarray) -> None:  # pragma: no cover - never a copy
        dst[...] = src

    def asarray(self, x: Any, dtype: Any = None) -> np.ndarray:
        if isinstance(x, torch.Tensor):
            x = x.detach().cpu().numpy()
        return np.array(x, dtype=self.float if dtype is None else dtype)

    def zeros(self, shape: tuple[int, ...], dtype: Any = None) -> np.ndarray:
        return np.zeros(shape, dtype=self.float if dtype is None else dtype)

    @staticmethod
    def full(shape: tuple[int, ...], value: Any, dtype: Any) -> np.ndarray:
        return np.full(shape, value, dtype=dtype)

    @staticmethod
    def arange(n: int) -> np.ndarray:
        return np.arange(n)

    @staticmethod
    def cat(xs: list[np.ndarray], axis: int) -> np.ndarray:
        return np.concatenate(xs, axis)

    @staticmethod
    def norm(x: np.ndarray) -> np.ndarray:
        return np.sqrt(x[..., 0] * x[..., 0] + x[..., 1] * x[..., 1] + x[..., 2] * x[..., 2])

    @staticmethod
    def amin(x: np.ndarray, axis: int) -> np.ndarray:
        return x.min(axis)  # the method skips np.amin's Python-level dispatch

    def to_long(self, x: np.ndarray) -> np.ndarray:
        return x.astype(self.long)

    def to_float(self, x: np.ndarray) -> np.ndarray:
        return x.astype(self.float)

    @staticmethod
    def copy(x: np.ndarray) -> np.ndarray:
        return x.copy()

    @staticmethod
    def flatnonzero(x: np.ndarray) -> list[int]:
        return np.flatnonzero(x).tolist()

    @staticmethod
    def first_true(x: np.ndarray) -> np.ndarray:
        """(B,) the index of each row's first True of a (B, A) bool array (0 where none)."""
        return x.argmax(1)

    @staticmethod
    def gather(x: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """``x[b, idx[b, i]]`` for a (B, A) array and (B, I) indices."""
        return np.take_along_axis(x, idx, 1)

    @staticmethod
    def numpy(x: np.ndarray) -> np.ndarray:
        return x


def get_ops(backend: str, dtype: Any = None, device: str | torch.device = "cpu") -> Any:
    if backend == "torch":
        return TorchOps(torch.float64 if dtype is None else dtype, device)
    if backend == "numpy":
        return NumpyOps(np.float64 if dtype is None else dtype)
    raise HarvestError(f"backend must be 'torch' or 'numpy', got {backend!r}")
