"""Data: SCARED, Hamlyn, StereoMIS and synthetic loaders, augmentation and the input pipeline.

See ``pipeline.py`` for the batch schema and ``docs/data.md`` for the layouts.
"""
