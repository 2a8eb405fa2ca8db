"""Demonstration data: the episode dataset file (:mod:`dmpc.data.dataset`) and its collector
(:mod:`dmpc.data.collect`, behind ``dmpc collect``).

Reading a dataset for training::

    from dmpc.data import Dataset
    ds = Dataset("data/go2.h5")
    x = ds.windows(32)                    # (N, 32, D) float32 [state, action] rows in Layout order
    power = ds.labels("mech_power", 32, offset=1)   # (N, 32) aligned privileged label
"""

from dmpc.data.dataset import Dataset, DatasetWriter, Episode, EpisodeInfo, export_minari

__all__ = ["Dataset", "DatasetWriter", "Episode", "EpisodeInfo", "export_minari"]
