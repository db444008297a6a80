"""Where a node's arm comes from: a URDF file, a robot_description parameter or topic, SS-arm III.

The order (docs/ros.md): the `urdf` file parameter if set; else the `robot_description` string
parameter (the URDF XML); else the `/robot_description` topic (std_msgs/String, reliable,
transient local, as robot_state_publisher publishes it), waited for up to
`robot_description_timeout` seconds; else the package's SS-arm III, with a warning. A file or
parameter that does not give the chain is a bad parameter (the node does not start); a
description on the topic that is not a URDF or lacks the base or tip link is logged in one line
and ignored, and the node goes on waiting for a good one. A later, different, good description
on the topic replaces the one in use (robot_state_publisher republishes when its URDF changes).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

from ssarm_force_estimator.model import RobotModel, UrdfError
from ssarm_force_estimator.model.urdf import parse_urdf_text
from ssarm_force_estimator.resources import default_urdf_path

TOPIC = '/robot_description'
DEFAULT_TIMEOUT = 5.0    # s: robot_state_publisher is usually up by then
PARAMETERS = {
    'robot_description': ('', 'URDF XML of the arm (used when urdf is empty; empty: the '
                              '/robot_description topic)'),
    'robot_description_timeout': (DEFAULT_TIMEOUT, 'seconds to wait for /robot_description '
                                                   'before the package SS-arm III (0: none)'),
}
# As robot_state_publisher: the last description is kept for subscribers that join later.
QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                 reliability=ReliabilityPolicy.RELIABLE,
                 durability=DurabilityPolicy.TRANSIENT_LOCAL)


def descriptor(name: str) -> ParameterDescriptor:
    """Return the (read-only) descriptor of one of PARAMETERS."""
    out = ParameterDescriptor(description=PARAMETERS[name][1], read_only=True)
    if name == 'robot_description_timeout':
        out.floating_point_range = [FloatingPointRange(from_value=0.0, to_value=3600.0)]
    return out


def declare_parameters(node: Node) -> dict[str, object]:
    """Declare PARAMETERS on `node` (those not declared yet) and return their values."""
    for name, (default, _) in PARAMETERS.items():
        if not node.has_parameter(name):
            node.declare_parameter(name, default, descriptor(name))
    return {name: node.get_parameter(name).value for name in PARAMETERS}


def model_from_text(text: str, base_link: str, tip_link: str, what: str) -> RobotModel:
    """Build the chain from URDF XML text; raise ValueError (one line naming `what`) if bad."""
    if not text.lstrip().startswith('<'):
        raise ValueError(f'{what} is not a URDF (no XML: {text.strip()[:40]!r})')
    try:
        return RobotModel(parse_urdf_text(text), base_link, tip_link)
    except UrdfError as exc:
        raise ValueError(f'{what}: {exc}') from exc


def model_from_file(path: str | Path, base_link: str, tip_link: str) -> RobotModel:
    """Build the chain from a URDF file; raise ValueError with the reason."""
    try:
        return RobotModel.from_urdf(Path(path), base_link, tip_link)
    except UrdfError as exc:
        raise ValueError(str(exc)) from exc


class RobotDescription:
    """The arm of one node, from the first of the sources above that gives the chain.

    `on_model(model, source)` is called with each model to use: from the constructor for a file
    or parameter (or the SS-arm III at once if the timeout is 0), later from the executor for the
    topic or the fallback. `model` is None while the node waits.
    """

    def __init__(self, node: Node, urdf: str, base_link: str, tip_link: str,
                 on_model: Callable[[RobotModel, str], None]) -> None:
        self.node = node
        self.base_link, self.tip_link = base_link, tip_link
        self.on_model = on_model
        self.model: RobotModel | None = None
        self.source = ''
        self._text: str | None = None     # the topic's URDF in use (None: file or parameter)
        self._subscription = None
        self._timer = None
        values = declare_parameters(node)
        self.timeout = float(values['robot_description_timeout'])
        self.parameter = str(values['robot_description'])
        self.urdf = urdf
        if urdf:
            self._use(model_from_file(urdf, base_link, tip_link), f'urdf {urdf}')
        elif self.parameter:
            self._use(model_from_text(self.parameter, base_link, tip_link,
                                      'parameter robot_description'),
                      'parameter robot_description')
        else:
            self._subscription = node.create_subscription(String, TOPIC, self._on_description,
                                                          QOS)
            if self.timeout > 0.0:
                node.get_logger().info(f'waiting up to {self.timeout:g} s for the arm on {TOPIC}')
                self._timer = node.create_timer(self.timeout, self._on_timeout,
                                                clock=Clock(clock_type=ClockType.STEADY_TIME))
            else:
                self._on_timeout()

    @property
    def waiting(self) -> bool:
        """True while no model is in use."""
        return self.model is None

    def rebuild(self, urdf: str, base_link: str, tip_link: str) -> RobotModel:
        """Return the chain base_link -> tip_link of the same source (a new `urdf` file if set).

        For a parameter change; raises ValueError with the reason (nothing changes then).
        """
        if urdf:
            return model_from_file(urdf, base_link, tip_link)
        if self.parameter:
            return model_from_text(self.parameter, base_link, tip_link,
                                   'parameter robot_description')
        if self._text is not None:
            return model_from_text(self._text, base_link, tip_link, TOPIC)
        return model_from_file(default_urdf_path(), base_link, tip_link)

    def set_links(self, urdf: str, base_link: str, tip_link: str) -> None:
        """Remember the links (and file) of the model the node now uses (after `rebuild`)."""
        self.urdf, self.base_link, self.tip_link = urdf, base_link, tip_link

    def _use(self, model: RobotModel, source: str) -> None:
        self.on_model(model, source)
        self.model, self.source = model, source

    def _on_description(self, msg: String) -> None:
        text = msg.data
        if text == self._text or self.urdf or self.parameter:
            return
        replaced = self.model is not None
        try:
            model = model_from_text(text, self.base_link, self.tip_link, TOPIC)
            self._use(model, TOPIC)   # the node may refuse it too (e.g. m_bar of another n)
        except ValueError as exc:
            still = f'keeping {self.source}' if replaced else 'still waiting for a good one'
            self.node.get_logger().error(f'{exc}: ignored, {still}')
            return
        self._cancel_timer()
        self._text = text
        if replaced:
            self.node.get_logger().info(f'new URDF on {TOPIC}: model replaced')

    def _on_timeout(self) -> None:
        self._cancel_timer()
        if self.model is not None:
            return
        fallback = default_urdf_path()
        try:
            model = model_from_file(fallback, self.base_link, self.tip_link)
            self.node.get_logger().warning(
                f'no URDF on {TOPIC} within {self.timeout:g} s (and no urdf or '
                f'robot_description parameter): using the package SS-arm III, {fallback}')
            self._use(model, f'SS-arm III {fallback}')
            self._text = fallback.read_text()   # the same URDF on the topic later: no change
        except ValueError as exc:
            self.node.get_logger().error(
                f'no usable URDF on {TOPIC} within {self.timeout:g} s and the package SS-arm '
                f'III does not fit ({exc}): still waiting for {TOPIC}')

    def _cancel_timer(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self.node.destroy_timer(self._timer)
            self._timer = None
