"""One module per `sparsekit` command."""
