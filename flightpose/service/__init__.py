"""The service: the ZeroMQ server, its settings and the messages it builds, its command line, the receiver, the
health probe and docs/protocol.md's writer."""
