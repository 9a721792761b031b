"""Wire formats: message schemas (:mod:`.messages`), the key contract (:mod:`.keys`), the system
configuration and bus settings (:mod:`.config`). msgpack and tomllib only; no zenoh, so a core
that takes a Config or a message imports without middleware."""
