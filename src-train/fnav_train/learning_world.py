"""The built-in world at the settings where the objectives' learning shows (issue 12's
learning-signal test and the miniature ablation in ``bench/bench_world_ablation.py`` use it, so
the two measure the same thing).

Start-goal paths of 2-5 m (the world's default is 3-9 m) and shards with a 16-frame history
(the release's is 8): the inverse head sees the last two images of the prompt and its label is
the action between frames t-1 and t, so only where the history's last frame is t-1 is the label
a function of what it sees. With 8 frames over the default paths that holds for 16% of samples
(a rule that knows the actions and answers the direction of the net rotation between the two
shown frames scores 0.664); here for 54% (that rule: 0.903).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from fnav_data.world import WorldOptions

LEARNING_WORLD = WorldOptions(episodes={"train": 160, "val_unseen": 40}, path_m=(2.0, 5.0))
LEARNING_HISTORY = 16
FEATURES = "targets"  # the cache name world-cpu.yaml's model reads its targets from


@dataclass(frozen=True)
class LearningWorld:
    world: Path
    weights: Path  # the frozen random tiny VGGT: the model's spatial encoder and the targets'
    train: Path
    val_unseen: Path


def prepare_learning_world(root: str | Path, *, whitening: bool = False) -> LearningWorld:
    """Makes (or reuses, step by step, what is already complete under ``root``) the world, the
    random tiny-VGGT weights, the train and val_unseen shards and their ``targets`` feature
    caches; ``whitening`` adds the train split's feature statistics (``model.target_norm``
    standardise / whiten need them)."""
    import fnav_data
    from fnav_data.features import encode_features, feature_stats
    from fnav_data.world import load_world, synth_world, world_sources

    from fnav_train.spatial.registry import build_vggt_feature_encoder, write_random_weights

    root = Path(root)
    prepared = LearningWorld(root / "world", root / "vggt-tiny.safetensors", root / "train", root / "val_unseen")
    if not (prepared.world / "world.json").exists():
        synth_world(prepared.world, LEARNING_WORLD, overwrite=True, progress=False)
    sources = world_sources(prepared.world, load_world(prepared.world)["summary"])
    if not prepared.weights.exists():
        write_random_weights(prepared.weights, "tiny", seed=0)
    for split, dataset in (("train", prepared.train), ("val_unseen", prepared.val_unseen)):
        if not (dataset / "manifest.json").exists():
            fnav_data.build_shards([sources[split]], dataset, max_history=LEARNING_HISTORY, overwrite=True)
        if not (dataset / "features" / FEATURES / "meta.json").exists():
            encode_features(dataset, build_vggt_feature_encoder(prepared.weights, size="tiny"), name=FEATURES,
                            overwrite=True)
    if whitening and not (prepared.train / "features" / FEATURES / "whitening.npy").exists():
        feature_stats(prepared.train, FEATURES)
    return prepared
