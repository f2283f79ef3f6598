"""Who may do what: API keys, the authentication of requests, and the audit log of location reads."""
