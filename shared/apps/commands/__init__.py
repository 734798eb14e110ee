"""`d3f`'s command groups: each module's `register(sub)` adds its subcommands to the parser, each with its
handler (`args.handler(args)` → exit status)."""
