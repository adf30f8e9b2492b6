"""The operator's live view: raw beside stabilized, and the run's numbers charted, in a browser.

* :mod:`.tap`: :class:`ViewTap`, a tap of the run (like the overlays): it
  keeps references on the stabilizer's thread and does its JPEG work on a
  thread of its own;
* :mod:`.server`: the HTTP server (standard library, a thread per client)
  and why it is enough;
* :mod:`.hub`: what the run hands the pages, newest picture only;
* :mod:`.rows`: the numbers charted, from a frame record or a trace row;
* :mod:`.trace`: the same page for a finished run's trace (``stabcli view``);
* :mod:`.address`: ``HOST:PORT``, loopback by default, a token otherwise;
* ``page.html``: the page, one self-contained file (no CDN).
"""

from .address import DEFAULT_PORT, ViewAddress, is_loopback, parse_address
from .tap import ViewOptions, ViewTap
from .trace import serve_trace, trace_hub

__all__ = ["DEFAULT_PORT", "ViewAddress", "ViewOptions", "ViewTap", "is_loopback", "parse_address",
           "serve_trace", "trace_hub"]
