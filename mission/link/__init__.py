"""The sightings link, shared by both ends: authenticated, encrypted, chunked, acknowledged transfer of
outbox parts from the drones to the station. It imports nothing of the station.

- ``packet``: the wire format (ChaCha20-Poly1305 AEAD per packet, session nonces, replay window), link keys.
- ``keys``: link key files (hex text, mode 0600).
- ``schema``: what the stores at both ends share: the schema-version check, full-disk detection, their errors.
- ``outbox``: the drone's persistent store-and-forward queue of sightings.
- ``sender``: the drone's sender state machine reading the outbox (sans-IO, ``poll``/``receive``, any clock).
- ``inbox``: the protocol the receiver needs of the station's store (:class:`~mission.link.inbox.Inbox`).
- ``receiver``: the station's receiver state machine writing into an inbox (sans-IO).
- ``transports``: UDP and MAVLink (TUNNEL) carriers and the real-time loops driving sender and receiver.
- ``catalogue_sync``: the catalogue contract both ends share (changes, source, sink) and its wire format.
- ``catalogue_link``: the catalogue downlink's protocol, run by the receiver (server) and the sender (client).
- ``drone_link``: the drone's end running in the background (outbox, sender, UDP socket, thread).
- ``lossy_channel``: a lossy-link simulator with a simulated clock, for tests and benches.
- ``send``: sending an outbox to a station until it is empty (what ``sylvan link-send`` runs).
- ``cli``: ``sylvan link-send``'s arguments.
"""
