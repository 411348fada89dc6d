# Act from the policy prior alone, no search (PolicyPriorActor): training-time acting and
# evaluation both; the planning-budget baseline of TD-MPC (benchmarks/planning_budget.py).
mode: policy
