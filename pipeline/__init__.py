"""Recipes: the whole chain from object pool to a deployed zoo as one resumable job.

A recipe (configs/recipes/<name>.yaml, docs/recipes.md) names every stage: datasets, keypoint
training, quantization-aware fine-tuning, the segmentation network, turn models and the
export. `python -m pipeline run --recipe NAME --zoo DIR` (`make zoo RECIPE=NAME ZOO=DIR`) runs
the stages in order as the stages' own commands; a stage whose output is complete is skipped,
one that was cut resumes.
"""
