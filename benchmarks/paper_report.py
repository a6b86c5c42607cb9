"""The report of ``paper_tables.py``: its Markdown tables and its figure (the decisions are made in the table)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

#: What each row is, in the table's words: where it departs from the paper, and how.
ROW_NOTES = {
    "constant": "a constant depth (the floor)",
    "zero_shot": "the foundation's own head, no adaptation",
    "endodac_adapted_step0": "endodac_adapted before its first step",
    "endodac_published_step0": "endodac_published before its first step",
    "endodac_adapted": "DV-LoRA + ConvNeck + multi-scale decoders, learned K; the adapted starts",
    "endodac_published": "EndoDAC as published: random decoders, [source, target] pose pairs, pose x 0.001, the "
    "appearance flow from random heads on every loss term, one learning rate",
    "full_adapted": "full fine-tuning of the DepthNet (its learning rate chosen on validation); the adapted starts",
    "lora_adapted": "LoRA in place of DV-LoRA (u = v = 1, frozen), ConvNeck kept (Table 2 (i))",
    "dvlora_adapted": "DV-LoRA without the ConvNeck blocks (Table 2 (ii))",
    "convneck_adapted": "the ConvNeck blocks and decoders alone, no linear adapter",
    "given_K_adapted": "endodac_adapted with the data's K (Table 3)",
    "oracle": "DepthNet as endodac_adapted trained with the data's exact motion and K (no pose net, no lighting)",
}
METRIC_NAMES = {"abs_rel": "Abs Rel", "sq_rel": "Sq Rel", "rmse": "RMSE", "a1": "δ<1.25"}


def _cell(values: dict[str, Any], key: str, digits: int = 3) -> str:
    value = values.get(key)
    if value is None:
        return "-"
    std = values.get(f"{key}_std")
    return f"{value:.{digits}f} ± {std:.{digits}f}" if std is not None else f"{value:.{digits}f}"


def _rows_table(result: dict[str, Any], protocol: str) -> list[str]:
    lines = [
        "| row | runs | Abs Rel | Sq Rel | RMSE | δ<1.25 | val Abs Rel | ATE (mm) | fx % | fy % | cx % | cy % "
        "| Train. (M) | train min |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in result["rows"]:
        k = row.get("intrinsics_error_pct") or {}
        cells = [
            f"`{row['variant']}`",
            str(len(row["runs"])),
            *(_cell(row[protocol], m) for m in ("abs_rel", "sq_rel", "rmse", "a1")),
            f"{row['val'][protocol]:.3f}",
            _cell(row, "ate", 3),
            *(f"{k[n]:.1f}" if n in k else "-" for n in ("fx", "fy", "cx", "cy")),
            f"{row['trainable_params'] / 1e6:.2f}" if row.get("trainable_params") else "0",
            _cell(row, "train_minutes", 1),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _expectations_table(result: dict[str, Any]) -> list[str]:
    lines = [
        "| better | worse | protocol | metric | difference (worse - better) | 95 % interval | holds | claimed |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for e in result["expectations"]:
        low, high = e["ci95"]
        lines.append(
            f"| `{e['better']}` | `{e['worse']}` | {e['protocol']} | {METRIC_NAMES[e['metric']]} | "
            f"{e['difference']:+.4f} | [{low:+.4f}, {high:+.4f}] | {'**holds**' if e['holds'] else 'does not hold'} "
            f"| {'yes' if e.get('required') else ''} |"
        )
    return lines


def markdown(result: dict[str, Any]) -> str:
    """The tables (one per protocol), the orderings with their intervals, the time to beat zero-shot."""
    lines = [
        f"# EndoDAC's tables on the synthetic testbed ({result['preset']} preset)",
        "",
        f"Machine: {result['machine']}; this invocation {result['minutes']:.1f} minutes (finished runs are reused). "
        f"{result['steps']} steps per trained run, the DV-LoRA warm-up {result['warmup_steps']} steps "
        f"({100 * result['warmup_share']:.0f} % of the budget; u and v train for the rest); training frames "
        f"{result['frame_ids']}; foundations {result['foundation_seeds']} x seeds {result['seeds']}.",
        "",
        f"Registered before any row: {result['registered'] or '-'}",
        "",
        "| row | what |",
        "|---|---|",
        *(f"| `{r['variant']}` | {ROW_NOTES.get(r['variant'], '')} |" for r in result["rows"]),
        "",
        f"The adapted starts: {result['adapted']}.",
        "",
    ]
    for protocol, title in (("median_scaled", "median-scaled (EndoDAC's protocol)"), ("aligned", "aligned")):
        lines += [f"## Depth, {title}, test split (mean ± std over runs)", "", *_rows_table(result, protocol), ""]
    lines += [result["protocol"], "", "## The orderings, decided", "", *_expectations_table(result), ""]
    k = result.get("intrinsics")
    if k:
        worst = k["error_pct_max"]
        lines.append(
            f"- endodac_adapted's learned fx, fy within 10 % in every run: {'**holds**' if k['holds'] else 'does not hold'}"
            f" (the worst run: fx {worst['fx']:.1f} %, fy {worst['fy']:.1f} %, cx {worst['cx']:.1f} %, "
            f"cy {worst['cy']:.1f} %)"
        )
    full = result.get("full_learning_rate")
    if full:
        lines.append(f"- full fine-tuning's learning rate, chosen on validation: {full['chosen']:g} "
                     f"(mean validation Abs Rel per rate: {full['trials_val_abs_rel_mean']})")  # fmt: skip
    lines += [
        "",
        "## Time to beat zero-shot (validation, aligned)",
        "",
        "| run | steps | CPU minutes |",
        "|---|---|---|",
    ]
    steps = result.get("time_to_beat_zero_shot_steps", {})
    for name, minutes in result.get("time_to_beat_zero_shot_minutes", {}).items():
        lines.append(f"| {name} | {steps.get(name) if steps.get(name) is not None else 'never'} | "
                     f"{f'{minutes:.1f}' if minutes is not None else '-'} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def figure(path: Path, result: dict[str, Any], runs: dict[str, list[dict[str, Any]]], target: Path, preset) -> None:
    """The claimed orderings' differences with their intervals; endodac_adapted's validation curves against its
    foundation's zero-shot, and its photometric loss per step, the warm-up's end (the phase switch) marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    decided = [e for e in result["expectations"] if e["decided"] and e["metric"] == "abs_rel"]
    # one line per ordering, the figure as tall as the orderings need
    height = max(5.0, 0.3 * len(decided) + 1.0)
    fig, (ax_e, ax_v, ax_p) = plt.subplots(1, 3, figsize=(20, height), constrained_layout=True)
    labels = [f"{e['better']} < {e['worse']} ({e['protocol'].replace('_', '-')})" for e in decided]
    y = np.arange(len(decided))
    for i, e in enumerate(decided):
        low, high = e["ci95"]
        colour = "#2a9d8f" if e["holds"] else "#457b9d" if high < 0 else "#e76f51"  # blue: the reverse holds
        ax_e.errorbar(e["difference"], i, xerr=[[e["difference"] - low], [high - e["difference"]]], fmt="o",
                      color=colour, capsize=3)  # fmt: skip
    ax_e.axvline(0.0, color="black", linewidth=0.8)
    ax_e.set_yticks(y, labels, fontsize=7)
    ax_e.set(
        xlabel="Abs Rel difference (worse - better), 95 % interval",
        title="orderings (green: holds; blue: the reverse holds)",
    )
    zero = {r["foundation"]: r["val"]["aligned"] for r in runs.get("zero_shot", [])}
    warmup = result["warmup_steps"]
    for r in runs.get("endodac_adapted", []):
        curve = r.get("curve") or {}
        if not curve.get("val"):
            continue
        (line,) = ax_v.plot([p["step"] for p in curve["val"]], [p["aligned"] for p in curve["val"]], marker="o",
                            label=r["name"])  # fmt: skip
        if r["foundation"] in zero:
            ax_v.axhline(zero[r["foundation"]], color=line.get_color(), linestyle=":", linewidth=0.8)
        loss = np.asarray(curve.get("photometric", []), dtype=float)
        if len(loss):
            window = min(10, len(loss))  # a curve shorter than 10 steps (the smoke preset) as one window
            smooth = np.convolve(loss, np.ones(window) / window, mode="valid")
            ax_p.plot(np.arange(window, len(loss) + 1), smooth, label=r["name"], linewidth=0.8)
    for axis in (ax_v, ax_p):
        axis.axvline(warmup, color="grey", linestyle="--", linewidth=0.8, label=f"warm-up ends ({warmup})")
        axis.legend(fontsize=6)
    ax_v.set(xlabel="step", ylabel="val Abs Rel, aligned", title="endodac_adapted on validation (dotted: zero-shot)")
    ax_p.set(xlabel="step", ylabel="photometric loss (10-step mean)", title="endodac_adapted training loss")
    fig.savefig(path, dpi=110)
    plt.close(fig)
