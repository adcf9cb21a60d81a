"""A small OpenAI-compatible stand-in for the tests (no real model runs in CI).

The ``model`` field picks the behaviour: ``good`` answers correctly for the schema asked
(relations, plan, completion), ``invalid`` answers text that is not JSON, ``offschema``
answers JSON outside the vocabulary, ``slow`` sleeps past any client timeout.
``python -m tests.services.fake_openai PORT`` serves it.
"""

import asyncio
import json
import sys

import uvicorn
from fastapi import FastAPI, Request

app = FastAPI()
SEEN: list[dict] = []


def answer(schema_name: str, body: dict) -> dict:
    if schema_name == "scene_relations":
        names = body["response_format"]["json_schema"]["schema"]["properties"]["relations"]["items"]["properties"]["src"]["enum"]
        return {"relations": [{"src": names[0], "relation": "on", "dst": names[1]}]}
    if schema_name == "plan":
        return {"sub_goals": [{"skill": "put_into_bin", "objects": {"obj": "blue cube", "bin": "bin"}}]}
    if schema_name == "completion":
        return {"achieved": True, "reason": "the stand-in says so"}
    raise ValueError(schema_name)


@app.post("/v1/chat/completions")
async def chat(request: Request):
    body = await request.json()
    SEEN.append(body)
    model = body.get("model")
    name = body["response_format"]["json_schema"]["name"]
    if model == "slow":
        await asyncio.sleep(5)
    if model == "invalid":
        content = "Sure! Here are the relations: the cube is on the table."
    elif model == "offschema":
        content = json.dumps({"relations": [{"src": "x", "relation": "levitating", "dst": "y"}],
                              "sub_goals": [{"skill": "juggle", "objects": {}}], "achieved": "maybe"})
    else:
        content = json.dumps(answer(name, body))
    return {"id": "fake", "object": "chat.completion", "model": model,
            "choices": [{"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}]}


@app.get("/v1/seen")
async def seen():
    return SEEN


if __name__ == "__main__":
    uvicorn.run(app, host="127.0.0.1", port=int(sys.argv[1]), log_level="warning")
