"""Camera images, the top-down panel and the mosaic."""
