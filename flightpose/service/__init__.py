"""The service: the ZeroMQ server, its command line, the receiver, the health probe and docs/protocol.md's writer."""
