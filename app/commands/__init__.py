"""One module per `rfid-pose` subcommand (see `app.cli.COMMANDS`)."""
