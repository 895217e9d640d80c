"""Protocol errors shared by the codecs (the h11 split: our misuse versus the peer's garbage)."""


class LocalProtocolError(ValueError):
    """We asked the codec for something the protocol cannot express: a bug in the caller."""


class RemoteProtocolError(ValueError):
    """The peer sent bytes that do not decode: counted by streaming decoders, raised by one-shot ones."""
