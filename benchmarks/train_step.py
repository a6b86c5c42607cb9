"""The full EndoDAC training step, variants timed side by side in one run.

One step is what ``endodac_recipe.training.trainer.Trainer.train_step`` does per batch: the flow stage (forward, backward,
AdamW step of the optical-flow network) and the main stage (forward, backward, AdamW step of DepthNet
adapters, Pose-Intrinsics and appearance-flow networks); with ``--lighting off`` variants, the main
stage only. Random weights and a random batch (speed does not depend on values).

Each variant runs in its own worker process (its own import of ``endodac_recipe``, so a variant can be
another source tree, e.g. a git worktree of an earlier commit: ``--baseline-tree``), and the parent asks
the workers for one step each in turn (interleaved rounds), so load from other processes on a shared
machine hits every variant alike; the median per variant is reported with its ratio to the baseline
(the first variant). Per variant also: peak memory (CPU: the worker's peak RSS; CUDA: peak allocated)
and a per-network breakdown: forward time of each network inside the timed steps (hooks), and
forward + backward of each network alone at the step's batch shapes, train mode.

    python benchmarks/train_step.py                                  # quickstart config, this tree
    python benchmarks/train_step.py --baseline-tree /work/wt-baseline  # + today's code, side by side
    python benchmarks/train_step.py --config paper --repeats 2       # ViT-B, 256x320, batch 8
    python benchmarks/train_step.py --config paper --variants default --baseline-tree /work/wt-baseline
    python benchmarks/train_step.py --variants lighting-on --only "batched frames, NCHW"  # a subset
    python benchmarks/train_step.py --device cuda --dtype bf16 --config paper

Configs: quickstart (ViT-S, 96x128, batch 4; quickstart-128x160 its earlier size), paper (ViT-B, 256x320, batch 8), tiny (ViT-S, 64x96,
batch 2; for the test of this script).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

CONFIGS = {
    "quickstart": dict(backbone="vits", height=96, width=128, batch_size=4),
    # the quickstart's size until 2026-12-22 (the earlier rows of benchmarks/README.md)
    "quickstart-128x160": dict(backbone="vits", height=128, width=160, batch_size=4),
    "paper": dict(backbone="vitb", height=256, width=320, batch_size=8),
    "tiny": dict(backbone="vits", height=64, width=96, batch_size=2),
}
NETWORKS = ("depth", "pose", "position", "transform")
HERE = Path(__file__).resolve().parent.parent

# (label, tree: None = this one, build_system options, lighting)
VARIANTS_HERE = [
    # The default layout is chosen by device and input size (endodac_recipe.training.system.channels_last_pays).
    ("default: batched frames, layout by size, fused AdamW", {}, True),
    # The per-frame calls left the package on 2026-12-24 (tests/per_frame_reference.py keeps them as the tests'
    # reference); time them with --baseline-tree of a commit before that.
    ("batched frames, NCHW", {"channels_last": False}, True),
    ("batched frames, channels-last", {"channels_last": True}, True),
    # AdamW's per-tensor loop (torch's CPU default) in place of the fused kernel: the same update.
    ("default with the AdamW loop", {"fused": False}, True),
    ("default, lighting off", {}, False),
    # a pose warm-up step (--depth-start): the DepthNet's forward without gradients, no step for it
    ("default, DepthNet held (--depth-start)", {"depth_on": False}, True),
]


# ------------------------------------------------------------------------------------------- worker
def _worker(spec: dict) -> None:
    """Build the system, then answer 'step' (one timed step) and 'report' on stdin / stdout."""
    import inspect
    import resource

    import torch

    import endodac_recipe
    from endodac_recipe.config import quickstart_config
    from endodac_recipe.data.samples import TrainBatch

    # Chosen by the files of the tree imported, not by trying imports: an editable install of another tree can
    # serve a submodule this tree lacks.
    package = Path(endodac_recipe.__file__).parent
    if (package / "training" / "optimisers.py").is_file():  # the stage packages (2026-12-22 on)
        from endodac_recipe.training.optimisers import build_optimizers
        from endodac_recipe.training.system import build_system
    elif (package / "optimisers.py").is_file():  # a --baseline-tree with flat modules
        from endodac_recipe.optimisers import build_optimizers
        from endodac_recipe.system import build_system
    elif (package / "trainer.py").is_file():  # ... from before the optimisers module
        from endodac_recipe.system import build_system
        from endodac_recipe.trainer import build_optimizers
    else:  # ... and from before the trainer module (e.g. 4c8c4d6)
        from endodac_recipe.system import build_system
        from endodac_recipe.training import build_optimizers

    if spec["threads"]:
        torch.set_num_threads(spec["threads"])
    device = torch.device(spec["device"])
    dtype = torch.bfloat16 if spec["dtype"] == "bf16" else None
    clock = time.process_time if spec["clock"] == "process" else time.perf_counter
    config = quickstart_config(
        output_dir="unused", lighting=spec["lighting"], warmup_steps=10**6, **CONFIGS[spec["config"]]
    )
    torch.manual_seed(0)
    options = dict(spec["options"])
    fused = options.pop("fused", None)
    depth_on = options.pop("depth_on", True)
    if "device" in inspect.signature(build_system).parameters:  # the layout is chosen for the device it trains on
        options["device"] = device
    system = build_system(config, **options).to(device)
    if not depth_on:
        system.depth_on = False
    # From 2026-12-22 build_optimizers takes the optimisation options; a --baseline-tree before that, the config.
    takes_group = "optimisation" in inspect.signature(build_optimizers).parameters
    main_opt, flow_opt = build_optimizers(system, config.optimisation if takes_group else config)
    for group in [g for opt in (main_opt, flow_opt) if opt is not None for g in opt.param_groups]:
        if fused is not None:  # AdamW.step reads the group's flag at every step
            group["fused"] = fused
    # A --baseline-tree from before the option groups (e.g. 5c24284) has a flat config.
    data, optimisation = (config.data, config.optimisation) if hasattr(config, "optimisation") else (config, config)
    b, h, w = optimisation.batch_size, data.height, data.width
    frame_ids = tuple(data.frame_ids)
    frames = len(frame_ids)
    color = torch.rand(b, frames, 3, h, w, device=device)
    K = torch.tensor(
        [[0.82 * w, 0, 0.5 * w, 0], [0, 1.02 * h, 0.5 * h, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]], device=device
    )
    K = K.expand(b, 4, 4, 4).clone()
    batch = TrainBatch(
        frame_ids, color, (color * 1.1).clamp(0, 1), K, torch.linalg.inv(K), True, torch.arange(b), [""] * b
    )

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    forward_time = {name: 0.0 for name in NETWORKS}
    for name in NETWORKS:
        net = getattr(system, name)
        if net is None:
            continue
        start: list[float] = []

        def pre(module, args, start=start):
            sync()
            start.append(clock())

        def post(module, args, output, name=name, start=start):
            sync()
            forward_time[name] += clock() - start.pop()

        net.register_forward_pre_hook(pre)
        net.register_forward_hook(post)

    def autocast():
        return torch.autocast(device.type, dtype=dtype, enabled=dtype is not None)

    def step() -> float:
        sync()
        t0 = clock()
        if system.lighting:
            system.set_stage_modes("flow")
            with autocast():
                loss = system(batch, "flow").loss
            flow_opt.zero_grad(set_to_none=True)
            loss.backward()
            flow_opt.step()
        system.set_stage_modes("main")
        with autocast():
            loss = system(batch, "main").loss
        main_opt.zero_grad(set_to_none=True)
        loss.backward()
        main_opt.step()
        sync()
        return clock() - t0

    for _ in range(spec["warmup"]):
        step()
    for name in forward_time:
        forward_time[name] = 0.0
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    print("ready", flush=True)
    steps = 0
    for line in sys.stdin:
        if line.strip() == "step":
            seconds = step()
            steps += 1
            print(json.dumps({"seconds": seconds}), flush=True)
        elif line.strip() == "report":
            if device.type == "cuda":
                peak = torch.cuda.max_memory_allocated(device) / 2**20
            else:
                peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            alone = _networks_alone(system, batch, autocast, clock, sync)
            print(
                json.dumps(
                    {
                        "peak_mib": peak,
                        "forward_in_step": {k: v / max(steps, 1) for k, v in forward_time.items()},
                        "alone": alone,
                    }
                ),
                flush=True,
            )
            return


def _networks_alone(system, batch, autocast, clock, sync) -> dict[str, list[float]]:
    """Forward and backward seconds of each network alone, train mode, at the step's stacked batch shape."""
    import torch

    sources = [f for f in batch.frame_ids if f != 0]
    n = len(sources)
    target, target_aug = batch.frame(0), batch.frame(0, augmented=True)
    src = torch.cat([batch.frame(f, augmented=True) for f in sources])
    tgt = torch.cat([target_aug] * n)
    calls = {
        "depth": (lambda: system.depth(target_aug, mode="multiscale").disparities),
        "pose": lambda: (system.pose(src, tgt).T,),
        "position": (lambda: system.position(src, tgt).flow) if system.lighting else None,
        "transform": (lambda: system.transform(src, torch.cat([target] * n)).appearance_flow)
        if system.lighting
        else None,
    }
    out: dict[str, list[float]] = {}
    system.train()
    for name, call in calls.items():
        if call is None:
            continue
        params = [p for p in getattr(system, name).parameters() if p.requires_grad]
        best = [float("inf"), float("inf")]
        for _ in range(2):
            sync()
            t0 = clock()
            with autocast():
                outputs = call()
                loss = sum(o.float().square().mean() for o in outputs)
            sync()
            t1 = clock()
            if params:
                torch.autograd.backward(loss, inputs=params)
            sync()
            t2 = clock()
            best = [min(best[0], t1 - t0), min(best[1], t2 - t1)]
        out[name] = best
    return out


# ------------------------------------------------------------------------------------------- parent
class Worker:
    def __init__(self, label: str, tree: Path, spec: dict) -> None:
        self.label = label
        env = {**os.environ, "PYTHONPATH": str(tree)}
        self.proc = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(spec)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
            cwd=str(tree),
        )
        self.times: list[float] = []

    def _read(self) -> str:
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"worker '{self.label}' ended early (exit code {self.proc.wait()}); see its error above")
        return line.strip()

    def ready(self) -> None:
        while self._read() != "ready":
            pass

    def step(self) -> None:
        self.proc.stdin.write("step\n")
        self.proc.stdin.flush()
        self.times.append(json.loads(self._read())["seconds"])

    def report(self) -> dict:
        self.proc.stdin.write("report\n")
        self.proc.stdin.flush()
        result = json.loads(self._read())
        self.proc.wait()
        return result


def _versions() -> str:
    import platform

    import torch

    card = f", {torch.cuda.get_device_name()}" if torch.cuda.is_available() else ""
    return f"{platform.processor() or platform.machine()}, torch {torch.__version__}{card}"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", choices=sorted(CONFIGS), default="quickstart")
    parser.add_argument("--repeats", type=int, default=5, help="timed steps per variant (interleaved rounds)")
    parser.add_argument("--warmup", type=int, default=1, help="untimed steps per variant before the rounds")
    parser.add_argument("--threads", type=int, default=None, help="torch threads per worker (default: torch's choice)")
    parser.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    parser.add_argument("--dtype", choices=["fp32", "bf16"], default="fp32", help="bf16: autocast around both stages")
    parser.add_argument("--compare-dtypes", action="store_true", help="run the default variant in fp32 and in bf16")
    parser.add_argument(
        "--clock",
        choices=["wall", "process"],
        default="wall",
        help="process: the worker's CPU time (steadier on a shared CPU with --threads 1)",
    )
    parser.add_argument(
        "--baseline-tree",
        type=Path,
        default=None,
        help="another source tree (e.g. a worktree of an earlier commit) timed as the baseline",
    )
    parser.add_argument(
        "--variants",
        default="all",
        choices=["all", "default", "lighting-on"],
        help="default: only this tree's default (and the baseline tree)",
    )
    parser.add_argument(
        "--only",
        nargs="+",
        default=None,
        metavar="TEXT",
        help="keep only this tree's variants whose label contains a TEXT",
    )
    parser.add_argument("--markdown", type=Path, default=None, help="also write the table to this file")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        _worker(json.loads(args.worker))
        return
    if args.device == "cuda" and args.clock == "process":
        parser.error("--clock process measures CPU time; use --clock wall with --device cuda")
    common = dict(config=args.config, threads=args.threads, device=args.device, clock=args.clock, warmup=args.warmup)
    plan: list[tuple[str, Path, dict]] = []
    if args.baseline_tree is not None:
        package = args.baseline_tree / "endodac_recipe"
        if not any((package / name).is_file() for name in ("system.py", "training/system.py")):
            parser.error(f"--baseline-tree {args.baseline_tree} holds no endodac_recipe (no system.py)")
        for lighting in (True, False) if args.variants == "all" else (True,):
            plan.append(
                (
                    f"baseline tree {args.baseline_tree.name}" + ("" if lighting else ", lighting off"),
                    args.baseline_tree,
                    dict(common, options={}, lighting=lighting, dtype=args.dtype),
                )
            )
    chosen = (
        VARIANTS_HERE
        if args.variants == "all"
        else VARIANTS_HERE[:1]
        if args.variants == "default"
        else [v for v in VARIANTS_HERE if v[2]]
    )
    if args.only:
        chosen = [v for v in chosen if any(text in v[0] for text in args.only)]
        if not chosen:
            parser.error(f"--only {args.only} matches none of: " + "; ".join(v[0] for v in VARIANTS_HERE))
    for label, options, lighting in chosen:
        plan.append((label, HERE, dict(common, options=options, lighting=lighting, dtype=args.dtype)))
    if args.compare_dtypes:
        other = "fp32" if args.dtype == "bf16" else "bf16"
        plan.append((f"default, {other}", HERE, dict(common, options={}, lighting=True, dtype=other)))

    cfg = CONFIGS[args.config]
    print(
        f"# train_step: {args.config} ({cfg['backbone']}, {cfg['height']}x{cfg['width']}, batch {cfg['batch_size']}), "
        f"{args.device}, {args.dtype}, {args.threads or 'default'} threads, {args.clock} clock, "
        f"median of {args.repeats} interleaved steps after {args.warmup} warm-up; {_versions()}",
        flush=True,
    )
    workers = []
    for label, tree, spec in plan:
        # built one at a time: construction is not timed, and peak memory stays per variant
        worker = Worker(label, tree, spec)
        worker.ready()
        workers.append(worker)
    for _ in range(args.repeats):
        for worker in workers:
            worker.step()
    reports = [w.report() for w in workers]
    medians = [statistics.median(w.times) for w in workers]
    lines = ["| variant | median step | speed-up vs first | peak memory |", "|---|---|---|---|"]
    for worker, median, report in zip(workers, medians, reports):
        lines.append(f"| {worker.label} | {median:.3f} s | {medians[0] / median:.2f}× | {report['peak_mib']:.0f} MiB |")
    lines += [
        "",
        "| variant | " + " | ".join(f"{n} fwd in step / alone fwd+bwd" for n in NETWORKS) + " |",
        "|---|" + "---|" * len(NETWORKS),
    ]
    for worker, report in zip(workers, reports):
        cells = []
        for name in NETWORKS:
            alone = report["alone"].get(name)
            cells.append(
                "—" if alone is None else f"{report['forward_in_step'][name]:.3f} / {alone[0]:.3f}+{alone[1]:.3f} s"
            )
        lines.append(f"| {worker.label} | " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    print(table)
    if args.markdown is not None:
        args.markdown.write_text(table + "\n")


if __name__ == "__main__":
    main()
