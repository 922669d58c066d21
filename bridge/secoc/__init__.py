"""SecOC-style authenticated frames (off by default; ``[security] key_file`` / ``--key`` turns it on).

* :mod:`bridge.secoc.keyfile` - the 128-bit key file (``mrhil key new FILE``), refused if others can read it;
* :mod:`bridge.secoc.layout` - the security messages of the DBC (``Contract.security``);
* :mod:`bridge.secoc.mac` - AES-128-CMAC, the session-key derivation and the MAC inputs;
* :mod:`bridge.secoc.endpoint` - one node's handshake, signing and verification.

The scheme, its freshness, layout, MAC length and attack cost: docs/security.md.
"""

from bridge.secoc.endpoint import AuthResult, Role, SecOCError, SecureEndpoint, open_endpoint
from bridge.secoc.keyfile import KEY_BYTES, KeyFileError, load_key, new_key_file
from bridge.secoc.layout import AUTH_KINDS, SECURITY_KINDS, AuthSpec, HandshakeSpec, SecurityLayout

__all__ = [
    "AUTH_KINDS",
    "KEY_BYTES",
    "SECURITY_KINDS",
    "AuthResult",
    "AuthSpec",
    "HandshakeSpec",
    "KeyFileError",
    "Role",
    "SecOCError",
    "SecureEndpoint",
    "SecurityLayout",
    "load_key",
    "new_key_file",
    "open_endpoint",
]
