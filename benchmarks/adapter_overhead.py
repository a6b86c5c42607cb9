"""Adapter overhead, measured side by side in one run (CPU by default).

Training step of ViT-S/14 at 224×280, batch 2 (forward, loss, backward, AdamW step):
  * frozen base with gradients to the input (the floor any adapter pays),
  * PEFT LoRA r=4 on fc1/fc2 of every block,
  * DV-LoRA r=4 on the same targets, in the "lora" phase and in the "vector" phase.
Inference at 224×280:
  * ViT-S/14 base vs merged DV-LoRA (no ConvNeck: the merged model has the base architecture),
  * ViT-B/14 base vs merged DV-LoRA with ConvNeck at 4 blocks.
torch.compile (inductor) vs eager, ViT-S/14 with DV-LoRA r=4 and ConvNeck at 4 blocks (skip with --no-compile;
compiling takes minutes on a small CPU):
  * training step in the "lora" phase (the fused low-rank path), compiled vs eager,
  * inference of the unmerged adapted model, compiled vs eager.

Variants run interleaved (round robin) and the median per variant is reported, so slow drifts of
the machine hit every variant alike. Targets: DV-LoRA ≤ 1.00× PEFT LoRA and ≤ 1.05× the frozen base;
merged ≤ 1.01× base; merged + ConvNeck ≤ 1.05× base.

    python benchmarks/adapter_overhead.py [--repeats 15] [--threads 2] [--device cpu|cuda] [--dtype fp32|bf16]
                                          [--no-compile | --compile-only]

``--dtype bf16`` runs forward passes under bf16 autocast; CUDA work is synchronised around every timer.
"""

from __future__ import annotations

import argparse
import copy
import platform
import statistics
import time
from typing import Callable

import timm
import torch
from peft import LoraConfig, get_peft_model

import dvlora

HEIGHT, WIDTH, BATCH = 224, 280, 2
DTYPES = {"fp32": None, "bf16": torch.bfloat16}


def autocast(device: torch.device, dtype: torch.dtype | None):
    return torch.autocast(device.type, dtype=dtype, enabled=dtype is not None)


def vit(name: str, device: torch.device) -> torch.nn.Module:
    torch.manual_seed(0)
    return timm.create_model(name, pretrained=False, dynamic_img_size=True).to(device)


def train_step_fn(
    model: torch.nn.Module,
    x: torch.Tensor,
    input_grad: bool,
    forward: Callable | None = None,
    dtype: torch.dtype | None = None,
) -> Callable[[], None]:
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=1e-4) if params else None
    model.train()
    forward = forward or model.forward_features

    def step() -> None:
        inp = x.detach().requires_grad_(input_grad)
        with autocast(x.device, dtype):
            loss = forward(inp).float().square().mean()
        if optimizer is not None:
            optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if optimizer is not None:
            optimizer.step()

    return step


def infer_fn(
    model: torch.nn.Module, x: torch.Tensor, forward: Callable | None = None, dtype: torch.dtype | None = None
) -> Callable[[], None]:
    model.eval()
    forward = forward or model.forward_features

    def run() -> None:
        with (
            torch.no_grad(),
            autocast(x.device, dtype),
        ):  # not inference_mode: compiled graphs may not run on inference tensors
            forward(x)

    return run


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def measure(fns: dict[str, Callable[[], None]], repeats: int, warmup: int, device: torch.device) -> dict[str, float]:
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            sync(device)
            start = time.perf_counter()
            fn()
            sync(device)
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(values) for name, values in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    parser.add_argument("--dtype", choices=sorted(DTYPES), default="fp32", help="bf16: autocast around forward passes")
    parser.add_argument(
        "--size",
        nargs=2,
        type=int,
        default=[HEIGHT, WIDTH],
        metavar=("H", "W"),
        help="input size, multiples of 14 (default %(default)s)",
    )
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile rows")
    parser.add_argument("--compile-only", action="store_true", help="run only the torch.compile rows")
    args = parser.parse_args()
    height, width = args.size
    dtype = DTYPES[args.dtype]
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print(
        f"# adapter_overhead on {platform.processor() or platform.machine()}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, device {device}, {args.dtype}"
        + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else "")
    )
    x = torch.randn(BATCH, 3, height, width, device=device)
    if args.compile_only:
        compile_rows(x, args, device)
        return

    frozen = vit("vit_small_patch14_dinov2", device).requires_grad_(False)
    lora = get_peft_model(
        vit("vit_small_patch14_dinov2", device), LoraConfig(r=4, lora_alpha=4, target_modules=["fc1", "fc2"])
    )
    dv_config = dict(r=4, target_modules=["fc1", "fc2"], conv_neck_layers=[])
    dv_lora_phase = get_peft_model(vit("vit_small_patch14_dinov2", device), dvlora.DVLoraConfig(**dv_config))
    dv_vector_phase = get_peft_model(vit("vit_small_patch14_dinov2", device), dvlora.DVLoraConfig(**dv_config))
    train = {
        "frozen base (input grad)": train_step_fn(frozen, x, input_grad=True, dtype=dtype),
        "PEFT LoRA r=4": train_step_fn(lora, x, input_grad=False, dtype=dtype),
        "DV-LoRA r=4, lora phase": None,
        "DV-LoRA r=4, vector phase": None,
    }
    # The optimiser is built over every adapter tensor first (the documented rule), then the phase is set.
    train["DV-LoRA r=4, lora phase"] = train_step_fn(dv_lora_phase, x, input_grad=False, dtype=dtype)
    dvlora.set_phase(dv_lora_phase, "lora")
    train["DV-LoRA r=4, vector phase"] = train_step_fn(dv_vector_phase, x, input_grad=False, dtype=dtype)
    dvlora.set_phase(dv_vector_phase, "vector")
    t = measure(train, args.repeats, args.warmup, device)
    print(f"\nViT-S/14 training step, {height}x{width}, batch {BATCH} (median of {args.repeats}):")
    for name, value in t.items():
        print(f"  {name:28s} {value * 1000:8.1f} ms")
    for phase in ("lora", "vector"):
        name = f"DV-LoRA r=4, {phase} phase"
        print(f"  ratio {name} / PEFT LoRA     = {t[name] / t['PEFT LoRA r=4']:.3f}  (target <= 1.00)")
        print(f"  ratio {name} / frozen base   = {t[name] / t['frozen base (input grad)']:.3f}  (target <= 1.05)")

    base_s = vit("vit_small_patch14_dinov2", device)
    merged_s = get_peft_model(
        copy.deepcopy(base_s), dvlora.DVLoraConfig(init_weights=False, **dv_config)
    ).merge_and_unload()
    base_b = vit("vit_base_patch14_dinov2", device)
    merged_b = get_peft_model(
        copy.deepcopy(base_b), dvlora.DVLoraConfig(r=4, init_weights=False, conv_neck_layers=[2, 5, 8, 11])
    ).merge_and_unload()
    infer = {
        "ViT-S base": infer_fn(base_s, x, dtype=dtype),
        "ViT-S merged DV-LoRA": infer_fn(merged_s, x, dtype=dtype),
        "ViT-B base": infer_fn(base_b, x, dtype=dtype),
        "ViT-B merged DV-LoRA + ConvNeck": infer_fn(merged_b, x, dtype=dtype),
    }
    t = measure(infer, args.repeats, args.warmup, device)
    print(f"\nInference, {height}x{width}, batch {BATCH} (median of {args.repeats}):")
    for name, value in t.items():
        print(f"  {name:32s} {value * 1000:8.1f} ms")
    print(
        f"  ratio ViT-S merged / base            = {t['ViT-S merged DV-LoRA'] / t['ViT-S base']:.3f}  (target <= 1.01)"
    )
    print(
        f"  ratio ViT-B merged + ConvNeck / base = {t['ViT-B merged DV-LoRA + ConvNeck'] / t['ViT-B base']:.3f}"
        "  (target <= 1.05)"
    )
    if not args.no_compile:
        compile_rows(x, args, device)


def compile_rows(x: torch.Tensor, args: argparse.Namespace, device: torch.device) -> None:
    """Compiled vs eager, same model object for both (the compiled function shares its parameters)."""
    config = {"r": 4, "target_modules": ["fc1", "fc2"], "conv_neck_layers": [2, 5, 8, 11], "init_weights": False}
    trained = get_peft_model(vit("vit_small_patch14_dinov2", device), dvlora.DVLoraConfig(**config))
    compiled_features = torch.compile(trained.forward_features)
    # Both optimisers over every adapter tensor, built before the phase is set (the documented rule).
    eager_step = train_step_fn(trained, x, input_grad=False)
    compiled_step = train_step_fn(trained, x, input_grad=False, forward=compiled_features)
    dvlora.set_phase(trained, "lora")
    start = time.perf_counter()
    compiled_step()
    print(f"\n(training graph compiled in {time.perf_counter() - start:.0f} s)")
    t = measure({"eager": eager_step, "compiled": compiled_step}, args.repeats, args.warmup, device)
    print(f"ViT-S/14 + DV-LoRA + ConvNeck training step, lora phase, {HEIGHT}x{WIDTH}, batch {BATCH}:")
    for name, value in t.items():
        print(f"  {name:10s} {value * 1000:8.1f} ms")
    print(f"  ratio compiled / eager = {t['compiled'] / t['eager']:.3f}")

    served = get_peft_model(vit("vit_small_patch14_dinov2", device), dvlora.DVLoraConfig(**config)).eval()
    compiled_infer = torch.compile(served.forward_features)
    start = time.perf_counter()
    with torch.no_grad():
        compiled_infer(x)
    print(f"\n(inference graph compiled in {time.perf_counter() - start:.0f} s)")
    t = measure(
        {"eager": infer_fn(served, x), "compiled": infer_fn(served, x, forward=compiled_infer)},
        args.repeats,
        args.warmup,
        device,
    )
    print(f"ViT-S/14 + DV-LoRA + ConvNeck inference (unmerged), {HEIGHT}x{WIDTH}, batch {BATCH}:")
    for name, value in t.items():
        print(f"  {name:10s} {value * 1000:8.1f} ms")
    print(f"  ratio compiled / eager = {t['compiled'] / t['eager']:.3f}")


if __name__ == "__main__":
    main()
