"""PyTorch loading: a dataset's samples as the batches ``FutureNavModel.forward`` takes (the one
folder that imports torch).

- :mod:`.batches`: ``FutureNavDataset`` (one native image call per batch, shared-memory slots
  across DataLoader workers), ``make_dataloader``, ``BATCH_KEYS``;
- :mod:`.sampler`: ``ElasticSampler``, the deterministic, resumable distributed order;
- :mod:`.model_inputs`: ``to_model_inputs``, the float image tensors made on the training
  device from a batch's decoded 8-bit frames."""

from fnav_data.loader.batches import BATCH_KEYS, OPTIONAL_BATCH_KEYS, FutureNavDataset, identity, make_dataloader
from fnav_data.loader.model_inputs import per_sample_images, to_model_inputs
from fnav_data.loader.sampler import ElasticSampler

__all__ = ["BATCH_KEYS", "OPTIONAL_BATCH_KEYS", "ElasticSampler", "FutureNavDataset", "identity", "make_dataloader",
           "per_sample_images", "to_model_inputs"]
