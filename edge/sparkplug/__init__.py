"""Sparkplug B edge node (docs/SPARKPLUG.md): ``config`` (the ``sparkplug:`` block, pure),
``metrics`` (names, datatypes, values, report by exception; pure), ``payload`` (protobuf
messages from the generated ``sparkplug_b_pb2``), ``session`` (MQTT on its own threads,
store-and-forward), ``node`` (the observer and its DCMDs through the command inbox).
Nothing here is imported unless the configuration has a ``sparkplug:`` block, except
``config`` (by ``edge.config``)."""
