"""The IO layer: files the apps write and read (atomic writes, run folders, checkpoints, datasets).

Nothing here plans or steps physics; the engine never imports it.
"""
