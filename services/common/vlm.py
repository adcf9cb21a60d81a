"""Relations from a VLM behind any OpenAI-compatible chat-completions endpoint.

The frame goes as a PNG data URL with the object names; ``response_format`` demands a JSON
schema whose relation field is limited to the vocabulary; the answer is parsed strictly
(unknown names or relations are invalid). On a timeout, an HTTP error or an invalid answer
the geometric backend answers instead, and the result says why.
"""

from __future__ import annotations



from cbfocus.graph.scene_graph import Edge
from cbfocus.relations.base import RelationBackend, RelationQuery, RelationResult
from cbfocus.relations.vocab import RELATIONS, Relation
from services.common.openai_compat import ChatJSON, LLMError, image_part


def relation_schema(names: list[str]) -> dict:
    return {"type": "object", "additionalProperties": False, "required": ["relations"],
            "properties": {"relations": {"type": "array", "items": {
                "type": "object", "additionalProperties": False, "required": ["src", "relation", "dst"],
                "properties": {"src": {"type": "string", "enum": names},
                               "relation": {"type": "string", "enum": [r.value for r in RELATIONS]},
                               "dst": {"type": "string", "enum": names}}}}}}


def parse_relations(doc, names: list[str]) -> list[Edge]:
    if not isinstance(doc, dict) or not isinstance(doc.get("relations"), list) or set(doc) != {"relations"}:
        raise ValueError("answer must be an object with exactly the key 'relations'")
    edges = []
    for r in doc["relations"]:
        if not isinstance(r, dict) or set(r) != {"src", "relation", "dst"}:
            raise ValueError(f"relation entry {r!r} must have exactly src, relation, dst")
        if r["src"] not in names or r["dst"] not in names or r["src"] == r["dst"]:
            raise ValueError(f"relation {r!r} names unknown objects")
        if r["relation"] not in {x.value for x in RELATIONS}:
            raise ValueError(f"relation {r['relation']!r} is not in the vocabulary")
        edges.append(Edge(r["src"], r["dst"], Relation(r["relation"])))
    return edges


class VLMRelations:
    name = "vlm"

    def __init__(self, base_url: str, model: str, api_key: str | None, timeout_s: float,
                 fallback: RelationBackend) -> None:
        if not base_url or not model:
            raise ValueError("the vlm relation backend needs CBF_VLM_BASE_URL and CBF_VLM_MODEL")
        self.chat = ChatJSON(base_url, model, api_key, timeout_s)
        self.fallback = fallback

    def _ask(self, query: RelationQuery) -> list[Edge]:
        names = [o.name for o in query.objects] + ([query.gripper.name] if query.gripper else [])
        content: list[dict] = [{"type": "text", "text": (
            "Objects in the scene: " + ", ".join(names) + ". List every relation that holds, as directed "
            "triples (src relation dst) with relations from: " + ", ".join(r.value for r in RELATIONS) + ".")}]
        content += image_part(query.rgb)
        return parse_relations(self.chat.ask(content, "scene_relations", relation_schema(names)), names)

    def infer(self, query: RelationQuery) -> RelationResult:
        try:
            return RelationResult(self._ask(query), self.name)
        except LLMError as exc:
            reason = f"vlm {exc}"
        except ValueError as exc:
            reason = f"vlm answer invalid: {exc}"
        res = self.fallback.infer(query)
        return RelationResult(res.edges, self.fallback.name, fallback_reason=reason)
