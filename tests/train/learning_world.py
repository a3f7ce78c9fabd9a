"""Test scaffolding: the built-in world prepared for training, what ``scripts/demo.sh`` does with the
command line, as one function: the world, the frozen random tiny-VGGT weights, the train and
val_unseen shards and their ``targets`` feature caches, made step by step (what is already
complete under the root is reused).

The learning test (``tests/train/test_learning_signal.py``) uses it with a small world, the
miniature ablation (``bench/bench_world_ablation.py``) and the closed-loop bench
(``bench/bench_closed_loop.py``) with the demo's (``fnav-data synth-world``'s defaults) or their
own; all with the demo's recipe (``src-train/configs/world-cpu.yaml``). No product module imports
it (``tests/test_layout.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from fnav_data.world import WorldOptions

FEATURES = "targets"  # the cache name world-cpu.yaml's model reads its targets from


@dataclass(frozen=True)
class LearningWorld:
    world: Path
    weights: Path  # the frozen random tiny VGGT: the model's spatial encoder and the targets'
    train: Path
    val_unseen: Path


def prepare_learning_world(root: str | Path, options: WorldOptions | None = None, *,
                           whitening: bool = False) -> LearningWorld:
    """Makes (or reuses, step by step, what is already complete under ``root``) the world of
    ``options`` (default: the demo's, ``WorldOptions()``), the random tiny-VGGT weights, the train
    and val_unseen shards (the release's 8-frame history) and their ``targets`` feature caches;
    ``whitening`` adds the train split's feature statistics (``model.target_norm`` standardise /
    whiten need them)."""
    import fnav_data
    from fnav_data.features import encode_features, feature_stats
    from fnav_data.world import load_world, synth_world, world_sources

    from fnav_train.model.spatial.registry import build_vggt_feature_encoder, write_random_weights

    root = Path(root)
    prepared = LearningWorld(root / "world", root / "vggt-tiny.safetensors", root / "train", root / "val_unseen")
    if not (prepared.world / "world.json").exists():
        synth_world(prepared.world, options or WorldOptions(), overwrite=True, progress=False)
    sources = world_sources(prepared.world, load_world(prepared.world)["summary"])
    if not prepared.weights.exists():
        write_random_weights(prepared.weights, "tiny", seed=0)
    for split, dataset in (("train", prepared.train), ("val_unseen", prepared.val_unseen)):
        if not (dataset / "manifest.json").exists():
            fnav_data.build_shards([sources[split]], dataset, overwrite=True)
        if not (dataset / "features" / FEATURES / "meta.json").exists():
            encode_features(dataset, build_vggt_feature_encoder(prepared.weights, size="tiny"), name=FEATURES,
                            overwrite=True)
    if whitening and not (prepared.train / "features" / FEATURES / "whitening.npy").exists():
        feature_stats(prepared.train, FEATURES)
    return prepared
