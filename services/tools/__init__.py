"""Tools built on the services: :mod:`.launcher` (``clarkeflow up``), :mod:`.demo` with its
:mod:`.recorder` and :mod:`.summary`, :mod:`.inject` (example external client), :mod:`.bench`
(the benchmark suite behind ``clarkeflow bench``)."""
