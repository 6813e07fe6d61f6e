"""Write a checkpoint the way torch.save does, with CPython's pickler and no torch.

Stand-in `torch` modules make the pickler emit the same GLOBALs (torch.FloatStorage,
torch._utils._rebuild_tensor_v2); storages go out through persistent_id and their bytes
into <stem>/data/<key>, as in PyTorch's zip format. Usage: torch_like_save.py OUT.pth
"""
import collections
import io
import pathlib
import pickle
import struct
import sys
import types
import zipfile

torch = types.ModuleType("torch")
utils = types.ModuleType("torch._utils")
torch._utils = utils
sys.modules["torch"] = torch
sys.modules["torch._utils"] = utils


def _rebuild_tensor_v2(*args):
    raise RuntimeError("never called when saving")


utils._rebuild_tensor_v2 = _rebuild_tensor_v2
_rebuild_tensor_v2.__module__ = "torch._utils"


class FloatStorage:
    fmt = "<f"


class LongStorage:
    fmt = "<q"


for cls in (FloatStorage, LongStorage):
    cls.__module__ = "torch"
    setattr(torch, cls.__name__, cls)


class Storage:
    def __init__(self, kind, key, values):
        self.kind, self.key, self.values = kind, key, values


class Tensor:
    def __init__(self, storage, offset, size, stride):
        self.args = (storage, offset, size, stride)

    def __reduce_ex__(self, protocol):
        storage, offset, size, stride = self.args
        return (_rebuild_tensor_v2, (storage, offset, size, stride, False, collections.OrderedDict()))


class Saver(pickle.Pickler):
    def __init__(self, f):
        super().__init__(f, protocol=2)
        self.storages = {}

    def persistent_id(self, obj):
        if isinstance(obj, Storage):
            self.storages[obj.key] = obj
            return ("storage", obj.kind, obj.key, "cpu", len(obj.values))
        return None


weight = Storage(FloatStorage, "0", [0.0, 1.5, 3.0, 4.5, 6.0, 7.5])
state = collections.OrderedDict()
state["layer.weight"] = Tensor(weight, 0, (2, 3), (3, 1))
state["layer.column"] = Tensor(weight, 1, (2,), (3,))
state["scale"] = Tensor(Storage(FloatStorage, "1", [-0.125]), 0, (), ())
state["steps"] = Tensor(Storage(LongStorage, "2", [12]), 0, (), ())
state._metadata = collections.OrderedDict([("", {"version": 1})])

buf = io.BytesIO()
saver = Saver(buf)
saver.dump(state)
out = pathlib.Path(sys.argv[1])
stem = out.stem
with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as z:
    z.writestr(f"{stem}/data.pkl", buf.getvalue())
    z.writestr(f"{stem}/byteorder", "little")
    for key, s in saver.storages.items():
        z.writestr(f"{stem}/data/{key}", b"".join(struct.pack(s.kind.fmt, v) for v in s.values))
    z.writestr(f"{stem}/version", "3\n")
