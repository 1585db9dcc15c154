"""fusion-ablate: compare camera-LiDAR fusions for end-to-end driving on a surrogate benchmark."""

__version__ = "0.1.0"
