"""The bundled fern with a transient occluder in every training view, for the masks figures of
docs/training.md.

Each training view gets a box of one random colour over 40 % × 45 % of the image, at a random place
(a passer-by); the test views stay clean. Writes three scene folders beside each other:
    OUT/clean     the photos as they are
    OUT/occluded  the training views with their boxes
    OUT/masked    the same, and `images_8/masks/NAME.png` black over each box
Set-up: python3 -m venv ENV && ENV/bin/pip install pillow
Run:    ENV/bin/python benches/occluded_fern.py OUT
        then for V in clean occluded masked: nvs train OUT/V --out RUN-V --steps 5000 --max-size 252 \
            --max-gaussians 15000
"""

import json
import os
import random
import shutil
import sys

from PIL import Image, ImageDraw

FERN = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "scenes", "fern")


def main(out):
    random.seed(7)
    with open(os.path.join(FERN, "poses.json")) as f:
        entries = json.load(f)
    for variant in ["clean", "occluded", "masked"]:
        folder = os.path.join(out, variant)
        shutil.rmtree(folder, ignore_errors=True)
        os.makedirs(os.path.join(folder, "images_8", "masks"))
        with open(os.path.join(folder, "poses.json"), "w") as f:
            json.dump(entries, f)
    for e in entries:
        name = os.path.basename(e["file"])
        photo = Image.open(os.path.join(FERN, e["file"])).convert("RGB")
        save = lambda image, variant, file=name: image.save(os.path.join(out, variant, "images_8", file))
        save(photo, "clean")
        if e.get("split") == "test":
            save(photo, "occluded")
            save(photo, "masked")
            continue
        w, h = photo.size
        bw, bh = int(w * 0.4), int(h * 0.45)
        x, y = random.randint(0, w - bw), random.randint(0, h - bh)
        box = [x, y, x + bw - 1, y + bh - 1]
        occluded = photo.copy()
        ImageDraw.Draw(occluded).rectangle(box, fill=tuple(random.randint(0, 255) for _ in range(3)))
        save(occluded, "occluded")
        save(occluded, "masked")
        mask = Image.new("L", (w, h), 255)
        ImageDraw.Draw(mask).rectangle(box, fill=0)
        save(mask, "masked", os.path.join("masks", name + ".png"))
    print(f"{len(entries)} views, {sum(e.get('split') == 'test' for e in entries)} of them test views, in {out}")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: occluded_fern.py OUT")
    main(sys.argv[1])
