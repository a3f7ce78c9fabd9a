"""Spatial-feature targets: a dataset's frames through an encoder, pooled and cached once.

- :mod:`.cache`: the feature target cache, ``encode_features`` writes one (resumable),
  ``open_features`` reads it, ``feature_stats`` adds its covariance and whitening;
- :mod:`.encoders`: the encoder protocol, the built-in ``random-projection`` and how a name
  (built-in, entry point, ``MODULE:FACTORY``) finds an encoder."""

from fnav_data.features.cache import DEFAULT_ENCODE_BATCH, FeatureCache, encode_features, feature_stats, open_features

__all__ = ["DEFAULT_ENCODE_BATCH", "FeatureCache", "encode_features", "feature_stats", "open_features"]
