"""The long-running Eclipse Zenoh service, bag replay on the same code path, and a small client API."""
