"""data layer of mpen."""
