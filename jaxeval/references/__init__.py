"""Independent reference implementations of the protocol, used by tests and benchmarks only
(never by an evaluation run): they share inputs with jaxeval, not code."""
