"""Training pipelines (torch only): batched simulator, data collection, perception and policy training."""
