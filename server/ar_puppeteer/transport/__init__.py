"""zenoh: the only package that imports it (sessions, publishers, subscribers, liveliness)."""
