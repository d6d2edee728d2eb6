"""One flight: the sans-I/O flight machine, its journal and report, and the asyncio shell that pumps it."""
