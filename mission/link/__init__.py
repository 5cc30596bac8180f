"""The sightings link: authenticated, encrypted, chunked, acknowledged transfer of outbox parts.

- ``packet``: the wire format (ChaCha20-Poly1305 AEAD per packet, session nonces, replay window).
- ``drone``: the sender state machine reading the outbox (sans-IO: ``poll``/``receive`` with a clock).
- ``receiver``: the station side state machine writing into a store.
- ``simulator``: a lossy-link simulator with a simulated clock for tests.
- ``transports``: UDP and MAVLink (TUNNEL) carriers and the real-time loops.
"""
