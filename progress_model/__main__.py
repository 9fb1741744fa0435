"""`python -m progress_model VERB …`: an alias of `mcapprog VERB …` (the same app, e.g. `cache info`)."""

from mcaptools.cli import main

if __name__ == "__main__":
    main(prog_name="python -m progress_model")
