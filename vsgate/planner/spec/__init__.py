"""The plan request: its JSON schema, validation of its fields and of robot programs."""
