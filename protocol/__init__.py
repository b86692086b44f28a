"""covis wire protocol: key expressions, messages, codec, validation and Zenoh transport."""
