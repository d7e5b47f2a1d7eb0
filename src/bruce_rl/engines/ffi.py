"""A Python function as an XLA FFI target on the CPU, so that programs calling it can be cached.

``jax.pure_callback`` would do the same job, but JAX never writes a program with host callbacks to
its disk cache (``JAX_COMPILATION_CACHE_DIR``): every process that builds the MuJoCo C engine's
environment step compiled it again. An FFI custom call is named in the program instead, and a
later process that registers the same name loads the compiled program from the cache.

The handler is a ``ctypes`` function over the typed FFI's C structures (``xla/ffi/api/c_api.h``,
shipped in jaxlib: ``jax.ffi.include_dir()``): it answers XLA's metadata query, runs only at the
execute stage, views every argument and result buffer as a NumPy array (no copy) and returns an
``XLA_FFI_Error`` carrying the Python exception's message when the function raises.
"""

from __future__ import annotations

import ctypes
import threading
import traceback
from collections.abc import Callable, Sequence

import jax
import numpy as np

c = ctypes


class _ExtensionBase(c.Structure):
    pass


_ExtensionBase._fields_ = [("struct_size", c.c_size_t), ("type", c.c_int), ("next", c.POINTER(_ExtensionBase))]


class _ApiVersion(c.Structure):
    _fields_ = [("struct_size", c.c_size_t), ("extension_start", c.POINTER(_ExtensionBase)),
                ("major_version", c.c_int), ("minor_version", c.c_int)]


class _Metadata(c.Structure):
    _fields_ = [("struct_size", c.c_size_t), ("api_version", _ApiVersion), ("traits", c.c_uint32),
                ("state_type_id", c.c_int64)]


class _MetadataExtension(c.Structure):
    _fields_ = [("extension_base", _ExtensionBase), ("metadata", c.POINTER(_Metadata))]


class _Buffer(c.Structure):
    _fields_ = [("struct_size", c.c_size_t), ("extension_start", c.POINTER(_ExtensionBase)), ("dtype", c.c_int),
                ("data", c.c_void_p), ("rank", c.c_int64), ("dims", c.POINTER(c.c_int64))]


class _Buffers(c.Structure):   # XLA_FFI_Args and XLA_FFI_Rets: the same layout
    _fields_ = [("struct_size", c.c_size_t), ("extension_start", c.POINTER(_ExtensionBase)), ("size", c.c_int64),
                ("types", c.POINTER(c.c_int)), ("buffers", c.POINTER(c.c_void_p))]


class _Attrs(c.Structure):
    _fields_ = [("struct_size", c.c_size_t), ("extension_start", c.POINTER(_ExtensionBase)), ("size", c.c_int64),
                ("types", c.POINTER(c.c_int)), ("names", c.c_void_p), ("attrs", c.POINTER(c.c_void_p))]


class _CallFrame(c.Structure):
    _fields_ = [("struct_size", c.c_size_t), ("extension_start", c.POINTER(_ExtensionBase)), ("api", c.c_void_p),
                ("ctx", c.c_void_p), ("stage", c.c_int), ("args", _Buffers), ("rets", _Buffers), ("attrs", _Attrs),
                ("future", c.c_void_p)]


class _ErrorCreateArgs(c.Structure):
    _fields_ = [("struct_size", c.c_size_t), ("extension_start", c.POINTER(_ExtensionBase)), ("message", c.c_char_p),
                ("errc", c.c_int)]


_ERROR_CREATE = c.CFUNCTYPE(c.c_void_p, c.POINTER(_ErrorCreateArgs))


class _Api(c.Structure):   # the leading fields, up to the error constructor
    _fields_ = [("struct_size", c.c_size_t), ("extension_start", c.POINTER(_ExtensionBase)),
                ("api_version", _ApiVersion), ("internal_api", c.c_void_p), ("error_create", _ERROR_CREATE)]


_HANDLER = c.CFUNCTYPE(c.c_void_p, c.POINTER(_CallFrame))
_METADATA_EXTENSION, _EXECUTE, _ERROR_INTERNAL = 1, 3, 13
_API_VERSION = (0, 1)   # the typed FFI's first stable version, which XLA keeps supporting
#: XLA_FFI_DataType (xla::PrimitiveType) -> NumPy
_DTYPES = {1: np.bool_, 2: np.int8, 4: np.int32, 5: np.int64, 6: np.uint8, 8: np.uint32, 11: np.float32,
           12: np.float64}

_registered: dict[str, object] = {}   # name -> its ctypes handler (kept alive: XLA holds a bare pointer)
_lock = threading.Lock()


def _array(pointer) -> np.ndarray:
    b = c.cast(pointer, c.POINTER(_Buffer)).contents
    shape = tuple(b.dims[i] for i in range(b.rank))
    dtype = np.dtype(_DTYPES[b.dtype])
    n = int(np.prod(shape, dtype=np.int64))
    if n == 0:
        return np.zeros(shape, dtype)
    raw = (c.c_char * (n * dtype.itemsize)).from_address(b.data)
    return np.frombuffer(raw, dtype=dtype).reshape(shape)


def _handler(fn: Callable[[list[np.ndarray], list[np.ndarray]], None]):
    def handle(frame_pointer):
        frame = frame_pointer.contents
        ext = frame.extension_start
        if ext and ext.contents.type == _METADATA_EXTENSION:   # XLA asks which API the handler speaks
            meta = c.cast(ext, c.POINTER(_MetadataExtension)).contents.metadata.contents
            meta.api_version.major_version, meta.api_version.minor_version = _API_VERSION
            meta.traits = 0
            return None
        if frame.stage != _EXECUTE:
            return None
        try:
            args = [_array(frame.args.buffers[i]) for i in range(frame.args.size)]
            rets = [_array(frame.rets.buffers[i]) for i in range(frame.rets.size)]
            fn(args, rets)
            return None
        except Exception as e:   # an error of the program (XlaRuntimeError), not a silent garbage output
            message = f"{type(e).__name__}: {e}\n{traceback.format_exc()}".encode()
            api = c.cast(frame.api, c.POINTER(_Api)).contents
            err = _ErrorCreateArgs(c.sizeof(_ErrorCreateArgs), None, message, _ERROR_INTERNAL)
            return api.error_create(c.byref(err))
    return _HANDLER(handle)


def register(name: str, fn: Callable[[list[np.ndarray], list[np.ndarray]], None]) -> None:
    """``fn(arguments, results)`` as the CPU FFI target ``name``: it reads the argument arrays and
    writes every result array in place. A name registered once keeps its first function (the
    name must therefore say everything the function's results depend on)."""
    with _lock:
        if name not in _registered:
            handler = _handler(fn)
            jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(handler), platform="cpu")
            _registered[name] = handler


def call(name: str, result_shapes: Sequence[jax.ShapeDtypeStruct], *args):
    """The registered target ``name`` on ``args``; under ``vmap`` the whole batch goes in one call
    (``broadcast_all``, as ``jax.pure_callback``'s)."""
    return jax.ffi.ffi_call(name, tuple(result_shapes), vmap_method="broadcast_all")(*args)
