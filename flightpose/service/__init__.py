"""The service: the ZeroMQ server, its command line, the receiver and the health probe."""
