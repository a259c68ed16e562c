"""Messages for people and their tools, published at a low rate as rclpy messages (no fast
path): ``diagnostic_msgs/DiagnosticArray`` and the formation's RViz ``MarkerArray``."""

from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from pbc_formation.nodes.msgs.fields import set_stamp
from pbc_formation.nodes.msgs.limits import WORLD_FRAME

__all__ = ['diagnostics_msg', 'formation_markers']


def diagnostics_msg(name: str, values: dict, stamp_ns: int, level: int = 0,
                    message: str = '', hardware_id: str = '') -> DiagnosticArray:
    """``diagnostic_msgs/DiagnosticArray`` with one status carrying ``values`` as strings."""
    status = DiagnosticStatus(level=bytes([level]), name=name, message=message,
                              hardware_id=hardware_id)
    status.values = [KeyValue(key=str(k), value=_text(v)) for k, v in values.items()]
    msg = DiagnosticArray(status=[status])
    set_stamp(msg.header, stamp_ns)
    return msg


def _text(value) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if value is None:
        return ''
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return ','.join(_text(v) for v in value)
    return str(value)


def _marker(kind: int, marker_id: int, stamp_ns: int, frame_id: str, points, scale: tuple,
            color: tuple) -> Marker:
    m = Marker(type=kind, action=Marker.ADD, ns='formation', id=marker_id, points=points)
    set_stamp(m.header, stamp_ns)
    m.header.frame_id = frame_id
    m.scale.x, m.scale.y, m.scale.z = scale
    m.color = ColorRGBA(r=color[0], g=color[1], b=color[2], a=color[3])
    m.pose.orientation.w = 1.0
    return m


def formation_markers(tx, ty, edges, x, y, stamp_ns: int,
                      frame_id: str = WORLD_FRAME) -> MarkerArray:
    """Targets (spheres at the desired offsets placed on the fleet's centroid) and the graph
    edges between the current positions (a line list), namespace ``formation``."""
    targets = [Point(x=float(a), y=float(b), z=0.0) for a, b in zip(tx, ty)]
    lines = [Point(x=float(x[k]), y=float(y[k]), z=0.0) for i, j in edges for k in (i, j)]
    return MarkerArray(markers=[
        _marker(Marker.SPHERE_LIST, 0, stamp_ns, frame_id, targets, (0.08, 0.08, 0.08),
                (0.1, 0.8, 0.2, 0.8)),
        _marker(Marker.LINE_LIST, 1, stamp_ns, frame_id, lines, (0.02, 0.0, 0.0),
                (0.2, 0.4, 1.0, 0.9))])
