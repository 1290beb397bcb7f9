"""Reference implementations only the tests use: slow, plain oracles the services' fast paths
are held to (importable as ``reference`` because pytest puts ``tests/`` on the path)."""
