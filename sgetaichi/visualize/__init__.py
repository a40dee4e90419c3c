"""Pictures of a model's run over a scene: the paper's figures and a rerun recording.

- :mod:`.scene_run`: load a model from config + checkpoint, stream one scene, keep per-frame records;
- :mod:`.pca`: RGB colours from one PCA of the query features over all shown frames;
- :mod:`.hidden`: the hidden voxels of each frame (seen earlier, not visible now);
- :mod:`.figures`: the matplotlib figures (Gaussians by PCA, opacity, slot trajectories, occlusion strip);
- :mod:`.recording`: the rerun recording (needs rerun-sdk, the ``viz`` extra);
- :mod:`.make`: what ``tools/make_figures.py`` runs.

Nothing here is imported by the models, the training or the metrics.
"""
