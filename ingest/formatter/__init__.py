"""The network servers' JavaScript payload formatter (badge.js) and its generated codec YAML."""
