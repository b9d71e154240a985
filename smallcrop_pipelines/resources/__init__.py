"""smallcrop_pipelines.resources."""
