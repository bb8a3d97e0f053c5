"""The PyTorch reference of `cargo bench --bench vggt`: VGGT-1B with random weights, one forward pass.

Set-up (CPU only; nothing here downloads weights):
    python3 -m venv ENV && ENV/bin/pip install torch einops pillow numpy huggingface_hub
    and the model code of facebookresearch/vggt (the `vggt` package folder) on PYTHONPATH.
Run:
    PYTHONPATH=VGGT_SRC ENV/bin/python benches/vggt_reference.py --frames 2 [--dtype f32|bf16] [--point-head]

Runs what nvs's pipeline runs, as VGGT's own COLMAP demo does: the aggregator, the camera head and the
depth head; `--point-head` runs the whole model (`VGGT.forward`, the point head too). Prints a line with
seconds per frame (wall), total seconds, CPU seconds per frame and peak RSS (GB), the fields of the Rust
bench's table, so both can be run one after the other on the same machine, and a line with the seconds
of each part, as the Rust bench's child prints them.
"""

import argparse
import resource
import time

import torch

from vggt.models.vggt import VGGT


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=2)
    parser.add_argument("--width", type=int, default=518)
    parser.add_argument("--height", type=int, default=392)
    parser.add_argument("--dtype", choices=["f32", "bf16"], default="f32")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--point-head", action="store_true")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = VGGT(enable_track=False, enable_point=args.point_head).eval()
    rss_weights = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    images = torch.rand(args.frames, 3, args.height, args.width)

    seconds = {}

    def timed(name, f):
        start = time.perf_counter()
        result = f()
        seconds[name] = time.perf_counter() - start
        return result

    def run():
        if args.point_head:
            return timed("whole model", lambda: model(images))["depth"]
        tokens, patch_start = timed("aggregator", lambda: model.aggregator(images[None]))
        timed("camera head", lambda: model.camera_head(tokens))
        depth, _ = timed(
            "depth head",
            lambda: model.depth_head(tokens, images=images[None], patch_start_idx=patch_start),
        )
        return depth

    cpu0 = time.process_time()
    t0 = time.perf_counter()
    with torch.inference_mode():
        if args.dtype == "bf16":
            with torch.autocast("cpu", dtype=torch.bfloat16):
                depth = run()
        else:
            depth = run()
    run_s = time.perf_counter() - t0
    cpu_s = time.process_time() - cpu0
    _ = float(depth.float().sum())
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(
        f"RESULT torch-{args.dtype}{'-all-heads' if args.point_head else ''} {args.frames} {run_s / args.frames:.2f} {run_s:.1f} "
        f"{cpu_s / args.frames:.1f} {peak / 1e9:.2f} {rss_weights / 1e9:.2f} "
        f"threads={torch.get_num_threads()} torch={torch.__version__}"
    )
    print("(" + ", ".join(f"{name} {s:.1f} s" for name, s in seconds.items()) + ")")


if __name__ == "__main__":
    main()
