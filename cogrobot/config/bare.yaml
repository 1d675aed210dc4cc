# A run config with nothing set: every field at its code default (a base for tests and for new configs).
name: test
