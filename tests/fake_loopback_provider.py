"""Ray's fake multi-node provider with every launched node on its own loopback address.

The head's monitor loads it as provider ``type: external`` (module on the ``PYTHONPATH`` of ``ray start``).
The fake provider starts each node's raylet in the monitor's process without a node address, so Ray would
register it under the machine's network address; here each node gets the next of 127.0.0.3, .4, ...
(the head is 127.0.0.2), which Ray keeps as given. Nothing else of the provider changes.
"""

from __future__ import annotations

import functools

import ray._private.parameter
from ray.autoscaler._private.fake_multi_node.node_provider import FakeMultiNodeProvider

FIRST_NODE_HOST = 3


class LoopbackFakeProvider(FakeMultiNodeProvider):
    def __init__(self, provider_config, cluster_name):
        super().__init__(provider_config, cluster_name)
        self._next_host = FIRST_NODE_HOST

    def _create_node_with_resources_and_labels(self, node_config, tags, count, resources, labels):
        with self.lock:  # the provider's own lock: one node (and one address) at a time
            address, self._next_host = f"127.0.0.{self._next_host}", self._next_host + 1
            original = ray._private.parameter.RayParams
            ray._private.parameter.RayParams = functools.partial(original, node_ip_address=address)
            try:
                super()._create_node_with_resources_and_labels(node_config, tags, count, resources, labels)
            finally:
                ray._private.parameter.RayParams = original
