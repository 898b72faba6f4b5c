"""Fail-RAG verdict client: read the agent's verdicts over iceoryx2 from Python.

    from failrag_verdicts import VerdictSubscriber
    for v in VerdictSubscriber("cell1").verdicts():
        print(v.window_id, v.revision, v.overall_status, v.objects["payload"].reason)
"""

from .client import ObjectVerdict, Verdict, VerdictSubscriber, decode
from .contract import IncompatibleAgent, VerdictHeader, decode_header

__all__ = ["ObjectVerdict", "Verdict", "VerdictSubscriber", "decode", "IncompatibleAgent", "VerdictHeader", "decode_header"]
