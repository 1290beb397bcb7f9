"""docs/protocol.md agrees with the message models and with the key builder."""

from __future__ import annotations

from common import protocol_doc
from common.keys import Keys
from common.messages import REGISTRY


def test_generated_section_is_current():
    text = protocol_doc.DOC.read_text()
    assert protocol_doc.current_section(text) == protocol_doc.generate(), "run: python -m common.protocol_doc --write"


def test_every_message_is_documented_and_every_documented_key_is_built_by_keys():
    text = protocol_doc.DOC.read_text()
    for schema, cls in REGISTRY.items():
        assert f"### {cls.__name__} (`{schema}`)" in text
        for field in cls.model_fields:
            assert f"| `{field}` |" in text
    keys = Keys("p")
    built = {
        keys.joints("R"), keys.status("R"), keys.permit("R"), keys.curtain("S"), keys.detections("S"),
        keys.health("S"), keys.frame("S"), keys.raw_frame("S"), keys.cloud("S"), keys.pose("S"), keys.map, keys.static_map, keys.arbiter_state,
        keys.arbiter_incident, keys.arbiter_reset, keys.arbiter_reset_reply, keys.sim_world, keys.sim_intrusion,
        keys.alive("V", "I"),
    }
    documented = {"p/" + k.replace("<robot>", "R").replace("<sensor>", "S").replace("<service>", "V").replace("<id>", "I")
                  for k, *_ in protocol_doc.KEYS}
    assert documented == built
    carried = {msg for _, msg, *_ in protocol_doc.KEYS}
    assert {cls.__name__ for cls in REGISTRY.values()} <= carried
