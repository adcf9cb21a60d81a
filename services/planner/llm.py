"""LLM backends of the planner, over any OpenAI-compatible endpoint with JSON-schema output.

* :class:`LLMDecomposer`: instruction -> sub-goals, each an atomic skill of the registry with
  its object slots filled. An invalid or missing answer falls back to the rule-based
  decomposer, and the plan says so (``decomposer = "rule (llm fallback: ...)"``).
* :class:`LLMCompletion`: asks whether the sub-goal is achieved (``{"achieved": bool}``),
  with the frame when given. On any failure the fallback detector (geometric) answers
  instead; the step budget still applies after it.
"""

from __future__ import annotations



from cbfocus.planner.completion import CompletionContext, CompletionResult
from cbfocus.graph.scene_graph import SceneGraph
from cbfocus.planner.decompose import DecompositionError, RuleBasedDecomposer, make_sub_goal, scene_text
from cbfocus.planner.plan import Plan
from cbfocus.planner.skills import SKILLS
from services.common.openai_compat import ChatJSON, LLMError, image_part

PLAN_SCHEMA = {
    "type": "object", "additionalProperties": False, "required": ["sub_goals"],
    "properties": {"sub_goals": {"type": "array", "minItems": 1, "items": {
        "type": "object", "additionalProperties": False, "required": ["skill", "objects"],
        "properties": {"skill": {"type": "string", "enum": sorted(SKILLS)},
                       "objects": {"type": "object", "additionalProperties": {"type": "string"}}}}}}}
DONE_SCHEMA = {"type": "object", "additionalProperties": False, "required": ["achieved", "reason"],
               "properties": {"achieved": {"type": "boolean"}, "reason": {"type": "string"}}}


class LLMDecomposer:
    name = "llm"

    def __init__(self, chat: ChatJSON, fallback: RuleBasedDecomposer | None = None) -> None:
        self.chat, self.fallback = chat, fallback or RuleBasedDecomposer()

    def _prompt(self, instruction: str, scene: SceneGraph | list[str] | None) -> str:
        skills = "\n".join(f"- {s.name}: {s.description} (slots: {', '.join(k for k, _ in s.roles)})"
                           for s in SKILLS.values())
        if isinstance(scene, SceneGraph):   # the same scene description the rules plan from
            objs = "The scene (x away from the robot, y to its left):\n" + scene_text(scene) + "\n"
        else:
            objs = f"Objects in the scene: {', '.join(scene)}.\n" if scene else ""
        return (f"Split the robot instruction into a sequence of atomic skills.\nSkills:\n{skills}\n{objs}"
                f"Instruction: {instruction}\nAnswer with the skills in order and every slot filled with an object name.")

    def decompose(self, instruction: str, scene=None, image=None) -> Plan:
        """``image``: the first camera image, for a vision-language model (sent as a PNG)."""
        try:
            content = [{"type": "text", "text": self._prompt(instruction, scene)}, *image_part(image)]
            doc = self.chat.ask(content, "plan", PLAN_SCHEMA)
            goals = []
            for i, g in enumerate(doc["sub_goals"]):
                skill = SKILLS.get(g.get("skill"))
                if skill is None:
                    raise ValueError(f"sub-goal {i}: unknown skill {g.get('skill')!r}")
                slots = g.get("objects") or {}
                want = {k for k, _ in skill.roles}
                if set(slots) != want or not all(isinstance(v, str) and v.strip() for v in slots.values()):
                    raise ValueError(f"sub-goal {i}: objects must fill exactly the slots {sorted(want)}")
                goals.append(make_sub_goal(skill.name, **{k: v.strip().lower() for k, v in slots.items()}))
            if not goals:
                raise ValueError("no sub-goals")
            return Plan(instruction=instruction, sub_goals=goals, decomposer=self.name)
        except (LLMError, ValueError, KeyError, TypeError, AttributeError) as exc:
            plan = self.fallback.decompose(instruction, scene)  # may raise DecompositionError
            plan.decomposer = f"rule (llm fallback: {exc})"
            return plan


class LLMCompletion:
    name = "llm"

    def __init__(self, chat: ChatJSON, fallback=None) -> None:
        from cbfocus.planner.completion import GeometricCompletion

        self.chat = chat
        self.fallback = fallback or GeometricCompletion()
        self.last_error: str | None = None

    def check(self, ctx: CompletionContext) -> CompletionResult | None:
        g = ctx.graph
        facts = "; ".join(f"{e.src} {e.relation.value} {e.dst}" for e in g.edges) or "none"
        text = (f"Sub-goal: {ctx.sub_goal.text}. Objects: {', '.join(g.names)}. Relations now: {facts}. "
                "Is the sub-goal achieved?")
        content: list[dict] = [{"type": "text", "text": text}, *image_part(ctx.rgb)]
        try:
            doc = self.chat.ask(content, "completion", DONE_SCHEMA)
            if not isinstance(doc, dict) or not isinstance(doc.get("achieved"), bool):
                raise LLMError("answer lacks a boolean 'achieved'")
        except LLMError as exc:
            self.last_error = str(exc)
            r = self.fallback.check(ctx)
            if r is not None:
                r.reason = f"{r.reason} (llm fallback: {exc})"
            return r
        self.last_error = None
        if doc["achieved"]:
            return CompletionResult(True, True, str(doc.get("reason", ""))[:200], self.name)
        return None


__all__ = ["LLMCompletion", "LLMDecomposer", "DecompositionError"]
