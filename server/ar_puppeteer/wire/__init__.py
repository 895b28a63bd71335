"""Everything that crosses zenoh: key expressions, the CDR JointState codec, the attachment."""

PROTOCOL_VERSION = 1
