"""smallcrop_pipelines.capture."""
