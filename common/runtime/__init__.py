"""The service runtime, the only modules that import zenoh: :mod:`.node` (a service's session,
inputs, Status, Errors), :mod:`.publisher`, :mod:`.health` (peer liveliness and heartbeats),
:mod:`.session` (Zenoh config from the bus settings), :mod:`.cli` (the options every service takes)."""
