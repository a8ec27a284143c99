"""The built-in renderers (registered in `explain.plugin`): text, markdown, json, html."""
