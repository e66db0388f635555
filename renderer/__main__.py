"""The renderer's command line: python -m renderer COMMAND [--help] [flags].

    render         render one scene (a family variant or an XML file) into a buffer file
    dataset        noisy/reference buffer-file pairs of scene variants (resumable, shardable)
    refine         more samples for some of a dataset's references, added to theirs
    contact-sheet  every layer of some buffer files as one PNG
"""

import importlib
import sys

COMMANDS = {"render": "renderer.render", "dataset": "renderer.dataset", "refine": "renderer.refine",
            "contact-sheet": "renderer.contact_sheet"}


def main(argv: list[str]) -> int:
    if len(argv) < 2 or argv[1] in ("--help", "-?", "help"):
        print(__doc__.strip())
        return 0 if len(argv) >= 2 else 2
    if argv[1] not in COMMANDS:
        print(f"python -m renderer: unknown command '{argv[1]}' (one of {', '.join(COMMANDS)}; --help)",
              file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[argv[1]])
    return module.COMMAND.run(module.main, [f"python -m renderer {argv[1]}"] + argv[2:])


if __name__ == "__main__":
    sys.exit(main(sys.argv))
