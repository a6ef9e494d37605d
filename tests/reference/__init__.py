"""Reference implementations (test oracles) of the package's fast paths."""
