"""Wire formats: message schemas (:mod:`.messages`), the key contract (:mod:`.keys`), the system
configuration and bus settings (:mod:`.config`). msgpack, tomllib and the math of :mod:`common`
(layouts, the plan modes); no zenoh, so a core that takes a Config or a message imports without
middleware."""
