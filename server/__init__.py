"""`n0-serve`: the N0-VTLA policy server.

cli.py (flags, startup, signals) -> transport.py (ROUTER loop, dispatch) -> sessions.py (sessions,
tactile baselines) and policy.py (the model adapter) -> batching.py (the inference worker).
The wire protocol itself lives in client/protocol.py and client/codec.py, shared with clients.
"""
