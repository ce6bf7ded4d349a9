"""Data: motion capture in (``mocap``: BVH, retargeting onto Anny), the shipped pose set and
realistic random people (``poses``), synthetic scans, clouds and renders with known truth
(``synthetic``), and the training-data engine for the learned models (``engine``)."""
