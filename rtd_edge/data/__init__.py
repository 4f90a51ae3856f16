"""Reading rearrangement datasets: this project's layout and the authors' (goal/current/mask).

The reader (``layout``) needs only numpy and OpenCV; ``RTDDataset`` needs torch and is
imported on first use, so the torch-free base install can still read datasets.
"""

from rtd_edge.data.layout import load_meta, load_sample, sample_names

__all__ = ["RTDDataset", "load_meta", "load_sample", "sample_names"]


def __getattr__(name: str):
    if name == "RTDDataset":
        from rtd_edge.data.torch_dataset import RTDDataset

        return RTDDataset
    raise AttributeError(f"module 'rtd_edge.data' has no attribute {name!r}")
