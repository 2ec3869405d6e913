"""models layer of mpen."""
