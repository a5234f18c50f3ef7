"""Reads a legacy (pre-1.6, non-zip) PyTorch checkpoint into numpy arrays without torch.

The legacy layout (torch/serialization.py, `_legacy_load`) is five pickles and raw data:
magic number, protocol version, system info, the object itself (tensors refer to storages by
persistent id), the list of storage keys, then for each key an int64 element count followed by
the storage's little-endian bytes. Only what a state dict of float tensors needs is supported.
"""

import collections
import pickle
import struct

import numpy as np

LEGACY_MAGIC = 0x1950A86A20F9469CFC6C

_STORAGE_DTYPES = {
    "FloatStorage": np.float32,
    "DoubleStorage": np.float64,
    "HalfStorage": np.float16,
    "LongStorage": np.int64,
    "IntStorage": np.int32,
    "ByteStorage": np.uint8,
}


class _Storage:
    def __init__(self, dtype):
        self.dtype = dtype
        self.data = None


class _LazyTensor:
    """A tensor whose storage bytes come after the object pickle."""

    def __init__(self, storage, offset, size, stride):
        self.storage, self.offset, self.size, self.stride = storage, offset, tuple(size), tuple(stride)

    def materialise(self):
        item = np.dtype(self.storage.dtype).itemsize
        flat = self.storage.data[self.offset:]
        return np.lib.stride_tricks.as_strided(
            flat, shape=self.size, strides=tuple(s * item for s in self.stride)
        ).copy()


class _StorageType:
    def __init__(self, name):
        self.name = name


def _rebuild_tensor(storage, storage_offset, size, stride, *_ignored):
    return _LazyTensor(storage, storage_offset, size, stride)


class _Unpickler(pickle.Unpickler):
    def __init__(self, f, storages):
        super().__init__(f)
        self.storages = storages

    def find_class(self, module, name):
        if module == "collections" and name == "OrderedDict":
            return collections.OrderedDict
        if module == "torch._utils" and name in ("_rebuild_tensor_v2", "_rebuild_tensor"):
            return _rebuild_tensor
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name)
        raise pickle.UnpicklingError(f"unsupported global {module}.{name} in checkpoint")

    def persistent_load(self, saved_id):
        kind, storage_type, key, _location, _numel = saved_id[:5]
        if kind != "storage":
            raise pickle.UnpicklingError(f"unsupported persistent id {kind!r}")
        if key not in self.storages:
            self.storages[key] = _Storage(_STORAGE_DTYPES[storage_type.name])
        return self.storages[key]


def load_state_dict(path):
    """Returns {name: np.ndarray} for a legacy torch state dict file."""
    with open(path, "rb") as f:
        if f.read(2) == b"PK":
            raise ValueError(f"{path}: zip-format checkpoint; this reader handles the legacy format only")
        f.seek(0)
        magic = pickle.load(f)
        if magic != LEGACY_MAGIC:
            raise ValueError(f"{path}: not a legacy torch checkpoint (magic {magic!r})")
        pickle.load(f)  # protocol version
        pickle.load(f)  # system info (endianness, type sizes)
        storages = {}
        obj = _Unpickler(f, storages).load()
        keys = pickle.load(f)
        for key in keys:
            st = storages[key]
            (count,) = struct.unpack("<q", f.read(8))
            nbytes = count * np.dtype(st.dtype).itemsize
            raw = f.read(nbytes)
            if len(raw) != nbytes:
                raise ValueError(f"{path}: truncated storage {key}")
            st.data = np.frombuffer(raw, dtype=st.dtype)
    return {name: t.materialise() for name, t in obj.items() if isinstance(t, _LazyTensor)}
