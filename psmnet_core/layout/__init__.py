"""The layout after the network: post-processing into polygons, the metrics, two-way fusion."""
