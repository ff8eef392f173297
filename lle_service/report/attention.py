"""The paper's attention maps (its §4 "Visualization of the attention maps") of a SAC-LLE
checkpoint: ``lle-service attention`` and the report's attention figures."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from lle_service.rollout import rollout

STAGES = ("early", "middle", "late")


def stage_means(per_episode: list[np.ndarray]) -> dict[str, np.ndarray]:
    """Mean map of the early, middle and late thirds of each episode ([T, T] each),
    averaged over episodes."""
    out = {}
    for i, stage in enumerate(STAGES):
        parts = []
        for maps in per_episode:
            thirds = np.array_split(np.arange(len(maps)), 3)
            if len(thirds[i]):
                parts.append(maps[thirds[i]].mean(0))
        out[stage] = np.mean(parts, axis=0)
    return out


def plot_attention_maps(
    maps: dict[str, np.ndarray], reward_tokens: int, out_dir: Path, title: str
) -> list[Path]:
    """One heatmap PNG per stage plus a combined panel; axes mark the reward-feature tokens
    (0 .. reward_tokens-1) and the LLE-feature tokens (reward_tokens .. 2*reward_tokens-1)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    vmax = max(float(m.max()) for m in maps.values())
    n = 2 * reward_tokens
    ticks = [0, reward_tokens, n]
    labels = ["0", str(reward_tokens), str(n)]

    def draw(ax, stage: str, matrix: np.ndarray) -> Any:
        image = ax.imshow(matrix, cmap="viridis", vmin=0.0, vmax=vmax,
                          extent=(0, n, n, 0), interpolation="nearest")
        for pos in (reward_tokens,):
            ax.axhline(pos, color="white", lw=0.8)
            ax.axvline(pos, color="white", lw=0.8)
        ax.set_xticks(ticks, labels)
        ax.set_yticks(ticks, labels)
        ax.set_xlabel("key token (reward features | LLE features)")
        ax.set_ylabel("query token")
        ax.set_title(f"{stage} stage")
        return image

    paths = []
    for stage, matrix in maps.items():
        fig, ax = plt.subplots(figsize=(5, 4.4))
        image = draw(ax, stage, matrix)
        fig.colorbar(image, ax=ax, label="attention weight")
        fig.suptitle(title, fontsize=9)
        fig.tight_layout()
        path = out_dir / f"attention_{stage}.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        paths.append(path)
    fig, axes = plt.subplots(1, len(maps), figsize=(5 * len(maps), 4.4))
    for ax, (stage, matrix) in zip(np.atleast_1d(axes), maps.items()):
        image = draw(ax, stage, matrix)
    fig.colorbar(image, ax=list(np.atleast_1d(axes)), label="attention weight")
    fig.suptitle(title, fontsize=10)
    path = out_dir / "attention_stages.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    paths.append(path)
    return paths


def attention_report(
    checkpoint: str | Path, *, episodes: int, out_dir: Path, env_name: str | None = None,
    seed: int = 2_000_000,
) -> tuple[dict[str, np.ndarray], list[Path], dict[str, Any]]:
    """Roll out a checkpoint's policy, record the fusion's attention, write the heatmaps
    and the stage means (``attention_maps.npz``). Returns (maps, files, metadata)."""
    from lle_service.checkpoints import load_checkpoint

    module, experiment, meta = load_checkpoint(checkpoint)
    if not hasattr(module, "attention_maps"):
        raise ValueError(f"{checkpoint}: method {experiment.method!r} has no attention fusion")
    record = rollout(module, experiment, episodes, seed=seed, env_name=env_name,
                     record_attention=True)
    maps = stage_means(record.attention)
    reward_tokens = maps["early"].shape[0] // 2
    title = (f"{env_name or experiment.env.name} | {experiment.method} | seed "
             f"{experiment.seed} | {episodes} episode(s)")
    files = plot_attention_maps(maps, reward_tokens, out_dir, title)
    npz = out_dir / "attention_maps.npz"
    np.savez_compressed(npz, **maps)
    return maps, [*files, npz], meta
