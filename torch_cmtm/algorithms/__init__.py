"""The recursions of the CMTM framework (pure-torch reference implementations)."""
