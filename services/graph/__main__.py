from services.common.runner import run
from services.graph.api_router import make_app

run("graph", make_app)
