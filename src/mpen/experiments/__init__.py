"""experiments layer of mpen."""
