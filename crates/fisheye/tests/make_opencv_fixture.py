"""Writes opencv_remap.json: OpenCV's remap (INTER_LINEAR, uint8, constant border) of a
small random image through two maps, the release's fisheye map at a small size computed
with NumPy in float32 as the release computes it, and random coordinates (integers,
halves, borders, outside). Check time only; run with the release's OpenCV:

  python -m venv /tmp/cv47 && /tmp/cv47/bin/pip install opencv-python-headless==4.7.0.72 "numpy<2"
  /tmp/cv47/bin/python crates/fisheye/tests/make_opencv_fixture.py
"""
import json
import os

import cv2
import numpy as np


def release_map(fisheye_width, size):
    # The release's fisheye-to-equirectangular formula, written out here in NumPy float32.
    out_w = size * 2
    u, v = np.meshgrid(np.arange(out_w, dtype=np.float32), np.arange(size, dtype=np.float32))
    theta = 2 * np.pi * (u / out_w - 0.5)
    phi = np.pi * (v / size - 0.5)
    x = np.cos(phi) * np.sin(theta)
    y = np.cos(phi) * np.cos(theta)
    z = np.sin(phi)
    t2 = np.arctan2(z, x)
    p2 = np.arctan2(np.sqrt(np.square(x) + np.square(z)), y)
    r = fisheye_width * p2 / np.pi
    mx = 0.5 * fisheye_width + r * np.cos(t2)
    my = 0.5 * fisheye_width + r * np.sin(t2)
    clip = out_w // 4
    return mx[:, clip:clip * 3].astype(np.float32), my[:, clip:clip * 3].astype(np.float32)


rng = np.random.default_rng(7)
w, h = 48, 40
img = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
cases = []
mx, my = release_map(w, 24)
cases.append(("release", mx, my))
n = 20 * 30
rx = rng.uniform(-3, w + 2, n).astype(np.float32)
ry = rng.uniform(-3, h + 2, n).astype(np.float32)
rx[:60] = np.round(rx[:60])
ry[:60] = np.round(ry[:60])
rx[60:120] = np.round(rx[60:120]) + 0.5
rx[120:150] = np.float32(1 / 64) * np.arange(30)  # exact 1/64 steps: ties when rounding to 1/32
ry[150:180] = -1 + np.float32(1 / 32) * np.arange(30)
cases.append(("random", rx.reshape(20, 30), ry.reshape(20, 30)))
out = {"opencv": cv2.__version__, "numpy": np.__version__, "width": w, "height": h,
       "image": img.reshape(-1).tolist(), "cases": []}
for name, x, y in cases:
    res = cv2.remap(img, x, y, cv2.INTER_LINEAR)
    out["cases"].append({"name": name, "width": int(x.shape[1]), "height": int(x.shape[0]),
                         "map_x": [float(v) for v in x.reshape(-1)], "map_y": [float(v) for v in y.reshape(-1)],
                         "remap": res.reshape(-1).tolist()})
path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "opencv_remap.json")
with open(path, "w") as f:
    json.dump(out, f, separators=(",", ":"))
print("wrote", path)
