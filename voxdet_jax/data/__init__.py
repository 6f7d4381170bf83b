"""Host-side data: SemanticKITTI / KITTI-360 formats, synthetic scenes, LiDAR preprocessing, the input
pipeline, pictures. NumPy only (plus grain for the pipeline)."""
