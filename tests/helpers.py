"""Scene helpers for tests (the library's synthetic box scenes)."""

from cbfocus.scenes import look_at_camera, render_boxes  # noqa: F401
