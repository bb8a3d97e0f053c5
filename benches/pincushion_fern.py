"""The bundled fern seen through a pincushion lens, for the lens-coverage figures of docs/training.md.

Each photo of fern (taken as the pinhole truth, its own mild k1 set aside) is re-imaged through a
SIMPLE_RADIAL lens with k1 = 0.1 and the same focal length and centre: the distorted pixel x_d shows
what the pinhole sees at x with x_d = x (1 + k1 |x|^2). Such a lens reaches less far than the pinhole,
so when nvs undistorts the photos back, 7 % of each pinhole image (its corners) has no source pixel.
Writes:
    OUT/scene   the distorted photos in images_8/ and a poses.json that names the lens
    OUT/truth   the test views' pinhole photos halved (2×2 boxes, as `--max-size 252` loads them), named
                as `nvs render --cameras test` names its renders
Set-up: python3 -m venv ENV && ENV/bin/pip install pillow numpy
Run:    ENV/bin/python benches/pincushion_fern.py OUT
        nvs train OUT/scene --out RUN --steps 5000 --max-size 252 --max-gaussians 15000
        nvs render RUN --cameras test --gt --out R && nvs eval --renders R/renders --gt OUT/truth
        ENV/bin/python benches/pincushion_fern.py OUT --regions R/renders   (PSNR where the lens reaches
                and where it does not)
"""

import json
import os
import shutil
import sys

import numpy as np
from PIL import Image

FERN = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "scenes", "fern")
K1 = 0.1


def bilinear(image, u, v):
    """`image` (H×W×3 float) at pixel coordinates (u, v), pixel centres at +0.5, clamped at the border."""
    h, w, _ = image.shape
    x = np.clip(u - 0.5, 0, w - 1)
    y = np.clip(v - 0.5, 0, h - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    ax, ay = (x - x0)[..., None], (y - y0)[..., None]
    top = image[y0, x0] * (1 - ax) + image[y0, x1] * ax
    bottom = image[y1, x0] * (1 - ax) + image[y1, x1] * ax
    return top * (1 - ay) + bottom * ay


def through_the_lens(photo, fx, fy, cx, cy):
    """The photo the pincushion lens takes of what the pinhole `photo` shows."""
    h, w, _ = photo.shape
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    xd, yd = (u - cx) / fx, (v - cy) / fy
    # Newton on r (1 + k1 r^2) = r_d, from r = r_d.
    rd = np.hypot(xd, yd)
    r = rd.copy()
    for _ in range(20):
        r -= (r * (1 + K1 * r * r) - rd) / (1 + 3 * K1 * r * r)
    scale = np.where(rd > 0, r / np.maximum(rd, 1e-12), 1.0)
    return bilinear(photo, fx * xd * scale + cx, fy * yd * scale + cy)


def main(out):
    with open(os.path.join(FERN, "poses.json")) as f:
        entries = json.load(f)
    for folder in ["scene", "truth"]:
        shutil.rmtree(os.path.join(out, folder), ignore_errors=True)
    os.makedirs(os.path.join(out, "scene", "images_8"))
    os.makedirs(os.path.join(out, "truth"))
    for e in entries:
        photo = np.asarray(Image.open(os.path.join(FERN, e["file"])).convert("RGB"), dtype=np.float64)
        seen = through_the_lens(photo, e["fx"], e["fy"], e["cx"], e["cy"])
        name = os.path.basename(e["file"])
        Image.fromarray(np.round(seen).clip(0, 255).astype(np.uint8)).save(
            os.path.join(out, "scene", "images_8", name)
        )
        e["distortion"] = {"model": "SIMPLE_RADIAL", "k1": K1}
        if e.get("split") == "test":
            stem = os.path.splitext(e["file"])[0].replace("/", "_")
            h, w, _ = photo.shape
            half = photo[: h // 2 * 2, : w // 2 * 2].reshape(h // 2, 2, w // 2, 2, 3).mean(axis=(1, 3))
            Image.fromarray(np.round(half).astype(np.uint8)).save(os.path.join(out, "truth", stem + ".png"))
    with open(os.path.join(out, "scene", "poses.json"), "w") as f:
        json.dump(entries, f, indent=1)
    tests = sum(e.get("split") == "test" for e in entries)
    print(f"{len(entries)} views through k1 = {K1}, {tests} of them test views, in {out}")


def regions(out, renders):
    """PSNR of each test render against the truth over the pixels the lens reaches and the others."""
    with open(os.path.join(out, "scene", "poses.json")) as f:
        entries = [e for e in json.load(f) if e.get("split") == "test"]
    sums = {True: [0.0, 0], False: [0.0, 0]}
    for e in entries:
        stem = os.path.splitext(e["file"])[0].replace("/", "_") + ".png"
        render = np.asarray(Image.open(os.path.join(renders, stem)).convert("RGB"), dtype=np.float64) / 255
        truth = np.asarray(Image.open(os.path.join(out, "truth", stem)).convert("RGB"), dtype=np.float64) / 255
        h, w, _ = truth.shape
        s = w / e["width"]
        fx, fy, cx, cy = (e[k] * s for k in ["fx", "fy", "cx", "cy"])
        u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        x, y = (u - cx) / fx, (v - cy) / fy
        d = 1 + K1 * (x * x + y * y)
        su, sv = fx * x * d + cx, fy * y * d + cy
        reached = (su >= 0) & (su <= w) & (sv >= 0) & (sv <= h)
        err = ((render - truth) ** 2).mean(axis=2)
        for where in [True, False]:
            sums[where][0] += err[reached == where].sum()
            sums[where][1] += int((reached == where).sum())
    for where, name in [(True, "reached by the lens"), (False, "not reached")]:
        total, count = sums[where]
        print(f"{name}: {count} pixels, PSNR {-10 * np.log10(total / count):.2f} dB")


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[2] == "--regions":
        regions(sys.argv[1], sys.argv[3])
    elif len(sys.argv) == 2:
        main(sys.argv[1])
    else:
        sys.exit("usage: pincushion_fern.py OUT [--regions RENDERS]")
