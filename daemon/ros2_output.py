"""The optional ``[ros2]`` output: every prediction also as a ROS 2 message, the way rmw_zenoh sends it.

Off by default (``[ros2] enabled = false``). When on, the daemon's Zenoh session also

- declares the liveliness token of a ROS 2 node (``[ros2] node``, in namespace ``/``) and, per
  subject, that of a publisher on ``{[ros2] namespace}/{subject}/prediction`` of type
  ``intentd_msgs/msg/Prediction`` (so ``ros2 topic list`` shows the topic and ``ros2 topic echo``
  finds its type);
- puts each prediction, after the msgpack one, as CDR on the topic's rmw_zenoh key
  ``{domain_id}/{topic}/intentd_msgs::msg::dds_::Prediction_/RIHS01_...`` with rmw_zenoh's
  attachment (sequence number, source timestamp, GID).

The wire rules are :mod:`intentd.protocol.ros2_msgs`. The GID of each publisher is the first 16
bytes of the SHA-256 of its liveliness token (rmw_zenoh itself uses XXH3-128 of the token; the GID
is an opaque identifier to a subscriber). A subject whose name is not a ROS 2 name token (``-`` or
``.``, for example) has no ROS 2 topic: it is skipped, counted in ``skipped_subjects`` and logged
once. Failures never reach the prediction path: a failed put is counted and logged.
"""
from __future__ import annotations

import hashlib
import logging
import time

import msgpack
import zenoh

from intentd.daemon.config import Ros2Settings
from intentd.protocol import ros2_msgs

__all__ = ["Ros2Output"]

log = logging.getLogger("intentd.ros2")

NODE_ID = 0


class _Topic:
    __slots__ = ("publisher", "token", "gid", "seq")

    def __init__(self, publisher, token, gid: bytes):
        self.publisher, self.token, self.gid, self.seq = publisher, token, gid, 0


class Ros2Output:
    """ROS 2 publishers of one daemon on its Zenoh session; ``close()`` undeclares them."""

    def __init__(self, session: zenoh.Session, settings: Ros2Settings):
        self.session = session
        self.settings = settings
        self.zid = str(session.zid())
        self.topics: dict[str, _Topic | None] = {}
        self.published = 0
        self.failed = 0
        self.skipped_subjects = 0
        self._next_entity = 1
        self._node_token = session.liveliness().declare_token(
            ros2_msgs.node_token(settings.domain_id, self.zid, NODE_ID, "/", settings.node))
        log.info("ROS 2 output: node /%s, topics %s/<subject>/prediction, domain %d", settings.node,
                 settings.namespace, settings.domain_id)

    def topic_name(self, subject: str) -> str:
        return f"{self.settings.namespace.rstrip('/')}/{subject}/prediction"

    def _topic(self, subject: str) -> _Topic | None:
        if subject in self.topics:
            return self.topics[subject]
        name = self.topic_name(subject)
        problem = ros2_msgs.topic_name_problem(name)
        if problem is not None:
            self.skipped_subjects += 1
            log.warning("subject %r has no ROS 2 topic: %s", subject, problem)
            self.topics[subject] = None
            return None
        s = self.settings
        token_key = ros2_msgs.publisher_token(s.domain_id, self.zid, NODE_ID, self._next_entity, "/", s.node, name)
        self._next_entity += 1
        publisher = self.session.declare_publisher(
            ros2_msgs.topic_key(s.domain_id, name), congestion_control=zenoh.CongestionControl.DROP)
        token = self.session.liveliness().declare_token(token_key)
        topic = self.topics[subject] = _Topic(publisher, token, hashlib.sha256(token_key.encode()).digest()[:16])
        return topic

    def publish(self, subject: str, payload: bytes) -> None:
        """Publish the msgpack prediction ``payload`` of ``subject`` as a ROS 2 message."""
        topic = self._topic(subject)
        if topic is None:
            return
        try:
            fields = ros2_msgs.prediction_from_wire(msgpack.unpackb(payload))
            data = ros2_msgs.encode_prediction_cdr(fields, self.settings.frame_id)
            topic.seq += 1
            topic.publisher.put(data, attachment=ros2_msgs.attachment(topic.seq, time.time_ns(), topic.gid))
            self.published += 1
        except (zenoh.ZError, ValueError, KeyError, TypeError) as exc:
            self.failed += 1
            if self.failed == 1 or self.failed % 1000 == 0:
                log.warning("ROS 2 put for %s failed (%d so far): %s", subject, self.failed, exc)

    def forget(self, subject: str) -> None:
        topic = self.topics.pop(subject, None)
        if topic is not None:
            topic.token.undeclare()
            topic.publisher.undeclare()

    def counters(self) -> dict[str, int]:
        return {"ros2_published": self.published, "ros2_failed": self.failed,
                "ros2_skipped_subjects": self.skipped_subjects}
