"""The pose convention as text, importable without torch (manifest writers, inspect, verify).

See :mod:`msapr.model.pose` for the conversions."""

POSE_CONVENTION = (
    "position: camera centre in world coordinates (metres); "
    "orientation: unit quaternion (w, x, y, z), w >= 0, of the camera-to-world rotation; "
    "camera axes: x right, y down, z forward"
)
