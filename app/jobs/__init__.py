"""What job workers (``farm`` commands run by the server) and the job manager share: the event protocol."""
