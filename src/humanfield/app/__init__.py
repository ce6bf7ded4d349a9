"""The web app (``humanfield serve``): uploads, a job queue, and a 3D view of the result.

``uploads`` checks what a browser sends, ``jobs`` queues the long work, ``scene`` turns a
result folder into what is shown, and ``server`` is the viser app that ties them together.
"""
