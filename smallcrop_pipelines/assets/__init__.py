"""smallcrop_pipelines.assets."""
