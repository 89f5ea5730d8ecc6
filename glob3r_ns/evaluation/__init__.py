"""Evaluation: pose metrics against ground truth, the COLMAP anchors, the PSNR protocol, reports.

Modules (import them directly; this package imports neither nerfstudio nor pycolmap):

- ``splits``: natural name order and the protocol's ``[4::8]`` test split.
- ``ground_truth``: ``load_ground_truth`` for transforms.json / TUM / KITTI / COLMAP models.
- ``metrics``: ``pose_metrics`` (registration, RRA/RTA@1/5/15, AUC@5/@30, ATE, focal error).
- ``colmap_baseline``: ``run_colmap``, the COLMAP incremental and global (GLOMAP) anchors.
- ``psnr``: the Nerfacto novel-view PSNR protocol (ACE0 / Tanks and Temples), offline.
- ``nerfacto``: the protocol's Nerfacto (trainer config, offline LPIPS, torch >= 2.6 checkpoints).
- ``compare``: run several methods on one image folder and score them.
- ``report``: Markdown tables and PNG plots.
- ``tnt``: the whole Tanks-and-Temples benchmark, resumable.
"""
