"""Code both services share: error-to-status mapping, proto conversion, server plumbing."""
