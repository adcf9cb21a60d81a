from services.common.runner import run
from services.relations.api_router import make_app

run("relations", make_app)
