"""``svbrdf-tool view``: serve a reconstruction folder on localhost and open its report page."""

from __future__ import annotations

import click


@click.command("view")
@click.argument("out_dir", type=click.Path())
@click.option("--port", type=click.IntRange(0, 65535), default=0, show_default=True,
              help="Port on 127.0.0.1; 0 picks a free one.")
@click.option("--no-browser", is_flag=True, help="Only print the URL; open no browser.")
def command(out_dir, port, no_browser):
    """Serve OUT_DIR on http://127.0.0.1 and open its report.html in a browser; Ctrl-C stops.

    OUT_DIR is a reconstruction folder (or a batch's output root: its batch-summary.html).
    The page also opens straight from the file system; serving it is for browsers or
    settings that refuse file:// pages (docs/report.md).
    """
    import threading
    import webbrowser

    from ..outputs.report_html import page_of
    from ..outputs.report_viewer import make_server

    page = page_of(out_dir)
    server = make_server(out_dir, port)
    try:  # from here on Ctrl-C stops the server, whenever it comes
        url = f"http://127.0.0.1:{server.server_address[1]}/{page}"
        click.echo(f"serving {out_dir} at {url} (Ctrl-C stops)")
        if not no_browser:
            try:
                browser = webbrowser.get()
            except webbrowser.Error:
                click.echo("no browser found here: open the URL in one")
            else:  # in a thread: a text-mode browser would hold the terminal until it quits
                threading.Thread(target=browser.open, args=(url,), daemon=True).start()
        server.serve_forever()
    except KeyboardInterrupt:
        click.echo("stopped")
    finally:
        server.server_close()
