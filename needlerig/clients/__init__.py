"""needlerig.clients: programs that talk to the daemon over its control socket.

``connection`` (:class:`~needlerig.clients.connection.ControlClient`: one request at a time, events
queued between) and ``menu`` (the operator's terminal menu); ``needlerig ctl`` is
``needlerig.commands.ctl`` on the same connection. They import only the wire protocol
(``needlerig.service.protocol``) and the shared text module (``needlerig.text``): no state machine,
no numpy, no serial port.
"""
