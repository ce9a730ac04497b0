"""The field page (``capture-agent ui``): :mod:`.console` is what it shows and does, :mod:`.app` the aiohttp
application with its security, :mod:`.thumbnails` the pictures; ``page.html``/``page.js``/``page.css`` the page
itself (plain HTML and a little JavaScript, no build step)."""
