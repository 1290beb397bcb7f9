"""PLC instrumentation: where to mount the PLCs of a cell (paper Section IV-A, Algorithm 1).

``core`` holds the geometry, the score and the searches (numpy only, no I/O); ``layout``
reads layout TOML files; ``plot`` draws results; ``cli`` and ``bench`` are the
``plcsafe instrument`` and ``plcsafe bench instrument`` commands.
"""
