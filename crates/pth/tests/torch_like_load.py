"""Read a torch.save archive the way torch.load does, with CPython's unpickler and no
torch: prints {key: [dtype, shape, values]} as JSON. Usage: torch_like_load.py FILE.pth"""
import json
import pickle
import struct
import sys
import zipfile

FORMATS = {"FloatStorage": "<f", "LongStorage": "<q", "HalfStorage": "<e", "DoubleStorage": "<d"}


def rebuild_tensor_v2(storage, offset, size, stride, requires_grad, hooks, *rest):
    kind, data = storage
    values = []
    index = [0] * len(size)
    total = 1
    for n in size:
        total *= n
    for _ in range(total):
        values.append(data[offset + sum(i * s for i, s in zip(index, stride))])
        for d in reversed(range(len(size))):
            index[d] += 1
            if index[d] < size[d]:
                break
            index[d] = 0
    return [kind, list(size), values]


class Loader(pickle.Unpickler):
    def __init__(self, f, archive, prefix):
        super().__init__(f)
        self.archive, self.prefix = archive, prefix

    def find_class(self, module, name):
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return rebuild_tensor_v2
        if module == "torch" and name in FORMATS:
            return name
        if (module, name) == ("collections", "OrderedDict"):
            return dict
        raise pickle.UnpicklingError(f"unexpected global {module}.{name}")

    def persistent_load(self, pid):
        tag, kind, key, location, numel = pid
        assert tag == "storage" and location == "cpu"
        raw = self.archive.read(f"{self.prefix}data/{key}")
        fmt = FORMATS[kind]
        size = struct.calcsize(fmt)
        assert len(raw) == numel * size, (key, len(raw), numel)
        return kind, [struct.unpack(fmt, raw[i:i + size])[0] for i in range(0, len(raw), size)]


with zipfile.ZipFile(sys.argv[1]) as z:
    pkl = next(n for n in z.namelist() if n.endswith("/data.pkl"))
    prefix = pkl[: -len("data.pkl")]
    assert z.read(f"{prefix}byteorder") == b"little"
    import io
    state = Loader(io.BytesIO(z.read(pkl)), z, prefix).load()
print(json.dumps(state))
