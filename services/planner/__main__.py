from services.common.runner import run
from services.planner.api_router import make_app

run("planner", make_app)
