"""`python -m server [--host H] [--port P]`: see server/serve.py."""

from server.serve import main

main()
