"""``depth-server serve --web``: the results page of the rig whose token the browser presents (:mod:`.app`;
``page.html``/``page.js``/``page.css`` the page itself, plain HTML and a little JavaScript)."""
